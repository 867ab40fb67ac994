"""Trackers (oracle and dense BA), keyframing, covariances and the keyframe packet."""
