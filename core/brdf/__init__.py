"""IR reflectometry: Ward model, HBSAB fusion, fitting, BRDF cut and clustering."""
