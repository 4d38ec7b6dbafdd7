"""Importers (PLOT3D, meshio formats) and ugview's own file formats."""
