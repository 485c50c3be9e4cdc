"""The learner, the collectors and the drivers that run every lane of a program over the devices."""
