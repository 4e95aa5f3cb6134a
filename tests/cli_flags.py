"""Flags of a fast ``comtraq train`` for the tests that run it: no evaluations, checkpoints,
closing table or progress bar (``NO_EXTRAS``), and a small env (``SMALL_ENV``: 100 particles,
horizon 5)."""

NO_EXTRAS = ["--no-progress", "--eval-freq", "0", "--save-freq", "0", "--final-eval-seeds", "0"]
SMALL_ENV = ["--env-kwargs", "n_particles=100", "horizon=5"]
FAST_TRAIN = NO_EXTRAS + SMALL_ENV
