"""The paper's experiments and the demo: the job runner (pool, Ray, resume) and the
experiments it runs.
"""
