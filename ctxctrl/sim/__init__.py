"""Layer 2, above the plants: closed and open loop, references, disturbances, trajectories and the figures'
colours (style); imports only plants and core.
"""
