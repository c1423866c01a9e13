"""One station and one capture on it: the devices assembled from a station file (with their
retry and safety wrappers), the capture sequence (depth first, then the spectral scan), the MCAP
recorder, and the bring-up and reference-rig captures."""
