"""The experiments' plotting helper is ``common.plotting`` (shared with ``hpr report``, which as a
robot service may not import the experiments); this name keeps the experiments' imports."""

from common.plotting import (
                             DPI,
                             REFERENCE_Z,
                             figure,
                             mark_events,
                             pyplot,
                             reference,
                             shade_spans,
                             spans_where,
                             style,
                             zoom_inset,
)

__all__ = ["DPI", "REFERENCE_Z", "figure", "mark_events", "pyplot", "reference", "shade_spans", "spans_where",
           "style", "zoom_inset"]
