# Greenhouse schedule for `plantfuse run --config configs/pushbroom.sim.yaml --schedule configs/schedule.example.yaml`.
# Times are in `timezone`. Each entry has a cron expression (croniter syntax) OR an `every` interval
# (90s, 15min, 2h, 1d; slots at anchor + k*every), an optional daily window, and the plants to image
# at each slot (one capture per plant, in order).
timezone: Europe/Amsterdam
overlap: wait          # a slot arriving while a capture runs: wait (queue it) or skip
max_wait_s: 30min      # a queued slot that waited longer than this is skipped
catch_up: latest       # after downtime fire only the most recent missed slot (none: fire nothing)...
missed_grace_s: 15min  # ...and only if it is at most this old; the others are logged as missed
retry: {attempts: 2, backoff_s: 2min, factor: 2.0, max_backoff_s: 30min}

entries:
  - name: morning-bench-a
    cron: "0 8 * * *"            # every day at 08:00
    plants: [A-01, A-02, A-03, A-04]
  # on a station with a positioner (devices.positioner + devices.positions), an entry can list
  # positions instead of plants: the positioner moves to each before its capture
  # - name: gantry-round
  #   cron: "0 */3 * * *"
  #   positions: [bench-A-1, bench-A-2, bench-B-1]
  - name: daytime-check
    every: 2h
    anchor: 2026-01-01T07:00:00
    window: {start: "07:00", end: "19:00"}
    plants: [B-01]
