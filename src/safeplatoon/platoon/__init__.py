"""The platoon model: longitudinal dynamics (:mod:`.simulator`), the HDV car-following models
(:mod:`.models`), the head vehicle's disturbance scenarios (:mod:`.scenarios`) and the per-episode
HDV driver populations (:mod:`.population`). Knows nothing of controllers, RL or safety."""
