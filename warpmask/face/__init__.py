"""The face: mesh input and validation, its signed distance and ray casts on a Warp device, landmarks, and the
synthetic headform."""
