"""proin_pyg: ProIn motion forecasting on PyTorch Geometric and Lightning."""

__version__ = "0.1.0"
