"""Layer 6, the edge: the command line, serve, the plant server, export, the gym environments and the dashboard's
helpers.
"""
