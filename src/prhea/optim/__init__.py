"""Action-sequence optimisers behind one ask/tell interface."""

from prhea.optim.cmaes import CMAES, OPTIMIZERS, Optimizer, PyCMA, paper_population_size

__all__ = ["CMAES", "OPTIMIZERS", "Optimizer", "PyCMA", "paper_population_size"]
