"""VLA reference (PyTorch + transformers), tiny test models, and the Rust comparison."""
