"""The fidelity ladder : rung 1 (model, ideal
features, (58) exactly) and rung 2 (vision, rendered JPEG frames through the companion's
vision) in one process, both missions; scoring of any run from ground truth (``summary``),
its figures (``report``) and the replay of a logged flight into a fresh companion
(``replay``).  Above the vehicle and the companion: it is the only place both meet, apart
from the ground station."""
