"""Least-squares solvers below the models: the Levenberg-Marquardt seam and its backends."""
