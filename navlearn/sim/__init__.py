"""The simulated robot and its worlds: world files, the two-wheeled robot, its sonars and
camera, the noise model, the Gymnasium environment and its wrappers, and the batched
simulator that evaluates a fixed policy for many robots at once.
"""
