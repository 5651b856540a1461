"""InsActor itself: instruction (+ waypoints, + simulated history) -> plan -> physics."""
