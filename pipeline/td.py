"""Moved to `tetrapipe.pipeline.export.td` (the TetraDiffusion codec and import; its exporter
is `tetrapipe.pipeline.export.td_export`). This name stays importable for existing code: it
is the same module object, so every name and monkeypatching behave as before."""
import sys

from tetrapipe.pipeline.export import td as _td

sys.modules[__name__] = _td
