"""The ground station command line (arm, takeoff, follow, track, references, recording).
Nothing here yet: it arrives with the ground-station issue."""
