"""Trainer: the MOBC model, losses, training rounds and the Bayesian update (the mobc issue)."""
