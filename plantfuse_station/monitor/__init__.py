"""Looking after a running station: the status web page, the Foxglove live stream and alerts.

Each of them is a :class:`~plantfuse_station.operation.observer.DaemonObserver`: the daemon tells
its observers what happens (status written, capture progress, capture recorded, processing
done, every message the recorder takes) through a handful of cheap, non-blocking calls, and each
observer does its own work on its own thread, so none of them can slow acquisition.
"""
