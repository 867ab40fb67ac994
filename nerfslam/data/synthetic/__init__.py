"""The generated synthetic benchmark: procedural textured rooms, ray cast with exact ground truth."""
