"""Layer 5, above training: the evaluation sections (evaluate, experiments), their results, folders and the
paper's reproduction.
"""
