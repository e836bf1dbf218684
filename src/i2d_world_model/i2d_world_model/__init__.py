"""DiffDreamer: the video-diffusion world model, its training from rosbags, and the imagination service."""
