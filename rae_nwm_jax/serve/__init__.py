"""Planning next to the robot: a warm, batching HTTP server (``rae-nwm serve``, :mod:`.app`) around
one :class:`.planner.Planner`, and the same planner serialized with ``jax.export`` (:mod:`.export`)."""
