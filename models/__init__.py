"""Physics of the robot and its power sources: pure numpy/scipy, no bus (one home per equation)."""
