"""PyTorch reference of the M²Tok action tokenizer (SPEC §1), its trainer and exporter."""
