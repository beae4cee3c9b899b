"""Learning and applying a policy: tabular Q-learning, the trial loop, and the recorded
learning and application phases with their typed summaries.
"""
