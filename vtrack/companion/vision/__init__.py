"""Companion vision: JPEG frames → the measurable signals of the seed's Assumption 5.

- :mod:`.frames`: decode and sanity-check frames
- :mod:`.leader_pattern`: the leader's eight features, sub-pixel, labelled by the cue
- :mod:`.homography`: G (19), H (17), decomposition and solution choice
- :mod:`.reference`: the reference image F* and its intrinsics
- :mod:`.pipeline`: :class:`LeaderVision`, one frame in, a :class:`VisionResult` out
- :mod:`.markers`: ArUco ground markers for trajectory tracking (Appendix I)
"""
