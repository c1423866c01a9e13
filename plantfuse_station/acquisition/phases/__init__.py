"""The phases of a capture, one module each: header, positioning, lamps, dark, depth, fly scan,
views, finish. Each imports the shared :mod:`~plantfuse_station.acquisition.capture_context`,
never the plans that compose them (:mod:`plantfuse_station.acquisition.plans`)."""
