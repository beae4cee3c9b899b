"""The feature-based state space: the sonar and camera features and the quantiser that maps
them to a state index (paper section 3).
"""
