"""Identification of the model's parameters from recorded trials:
`classical` (the paper's Methods B procedure), `fit` (gradient fitting with
optax) and `uncertainty` (Gauss-Newton standard errors)."""
