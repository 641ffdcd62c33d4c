"""Layer 2, above the plants: the contextual Transformer (transformer), its KV cache, its compiled step and the
checkpoint format; imports only plants and core.
"""
