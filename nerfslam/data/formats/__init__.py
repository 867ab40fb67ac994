"""Readers and writers of the dataset formats researchers already have: Replica, TUM RGB-D and
transforms.json."""
