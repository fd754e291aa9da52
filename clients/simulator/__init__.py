"""The simulator: a websocket client that stands in for SEAN (the VR world) and its participant.

`world` is the pure, seeded 2D world, `rater` the participant's answer model, `client` the I/O
shell; `load` the constant frames and client processes the benchmarks load a server with; `demo`
drives them all against a server of its own (`sean-together demo`).
"""
