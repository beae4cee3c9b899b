"""Environmental change adaptation (paper section 4): the change monitor, S_r and S_u, the
restricted relearning with its typed summary, and the sequence of worlds.
"""
