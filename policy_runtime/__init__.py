"""Policy runtime: observation, action mapping, frozen actor, controllers, the 100 Hz loop."""
