"""Networks: vision, language, prefix, force encoders, action expert, adapter, teacher, flow
matching, rotations."""
