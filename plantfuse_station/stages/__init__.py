"""Pipeline stages (glue from :class:`plantfuse_station.stages.pipeline.CaptureInputs` to the pure
functions of :mod:`processing`). Importing this package registers them all."""

import importlib

# one module per stage; each registers itself with plantfuse_station.stages.pipeline.register_stage
for _name in ("preview", "fusion", "registration", "correction", "multiview", "traits", "model"):
    importlib.import_module(f"{__name__}.{_name}")
