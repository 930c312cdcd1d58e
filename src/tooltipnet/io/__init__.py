"""Reading and writing masks and keypoints in the formats of the field."""
