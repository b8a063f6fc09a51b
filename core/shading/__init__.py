"""Lighting integrals D(n) and S(n, wo; alpha): exact, Haar-wavelet and fast integrators."""
