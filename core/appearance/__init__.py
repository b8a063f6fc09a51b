"""RGB appearance: rho_d per point (percentile histograms) and rho_s per cluster."""
