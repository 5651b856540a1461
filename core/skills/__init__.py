"""The low-level skill tracker: a CVAE over (state, next target) trained through physics."""
