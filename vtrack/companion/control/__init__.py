"""The seed's controllers as pure functions: leader-following (23)-(58) in
:mod:`.leader_follower`; trajectory tracking (83)-(104) arrives with its issue."""
