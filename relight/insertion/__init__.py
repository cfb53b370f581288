"""§3-4 of the paper: Pixel Data Array, pixel-shaft hierarchy, shadow rays, indirect change,
differential rendering."""
