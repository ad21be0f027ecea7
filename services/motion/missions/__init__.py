"""Mission files shipped with the motion service (package data; default.json is the default mission)."""
