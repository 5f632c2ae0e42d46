"""Adapters: hook mapdiffusion into existing predictors (QCNet, VectorNet, polyline encoders).

Shipped as ``mapdiffusion.adapters``; they wrap the host module instance and never fork it."""
