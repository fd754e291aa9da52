"""The simulator: a websocket client that stands in for SEAN (the VR world) and its participant.

`world` is the pure, seeded 2D world, `rater` the participant's answer model, `client` the I/O
shell.
"""
