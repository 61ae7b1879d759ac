"""Running the main job: config, the stream, the results folder, tables, batches, the lock."""
