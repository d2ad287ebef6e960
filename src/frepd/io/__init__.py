"""File input and output: meshes in, results out."""
