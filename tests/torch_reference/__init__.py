"""Independent PyTorch implementations of the reference models, used only by parity tests.

Written from ``shared/spec/REFERENCE.md`` (sections 2-4 and 9), channels-first like the authors'
code, with exactly the reference state-dict keys and shapes.
"""
