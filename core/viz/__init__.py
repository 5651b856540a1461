"""Viser visualisation: the humanoid drawer, clip playback and still renders."""
