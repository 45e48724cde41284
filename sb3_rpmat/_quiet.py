"""Imported first by the package, so that gym's notice is dropped before Stable-Baselines3 imports gym."""

from sb3_rpmat.common.notices import quiet_gym

quiet_gym()
