"""Reference models: QCNet-compatible map encoder, VectorNet and the predictors built on them."""
