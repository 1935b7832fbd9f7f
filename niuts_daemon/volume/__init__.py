"""3-D ultrasound volumes: PLUS-compatible reconstruction from tracked frames, volume files."""
