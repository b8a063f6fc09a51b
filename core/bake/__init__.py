"""The asset: ball-pivoting mesh, UVs, texture baking and export."""
