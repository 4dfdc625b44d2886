"""Least-squares solvers below the models: problems and Levenberg-Marquardt solvers as values, and their backends."""
