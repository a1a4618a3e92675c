"""A run: the pipeline that turns frames into poses, and the track() API that sets it up."""
