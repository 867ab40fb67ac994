"""Frames and sequences, the dataset formats and the synthetic benchmark."""
