"""What a capture leaves on disk and reading it back: the MCAP schemas, replay into processing
inputs, salvage and recovery of damaged files, inspection and reprocessing of old captures."""
