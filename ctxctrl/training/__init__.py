"""Layer 4, above the controllers: the curriculum trainer (train), its run folders and the dashboard's training
jobs.
"""
