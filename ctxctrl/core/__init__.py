"""Layer 0, below everything: argument checks (validation), the safe write and read path (safe_io) and where the
package's own files lie (paths).
"""
