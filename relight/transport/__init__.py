"""§2.1 of the paper: ray casting, patches, form factors, radiosity and the forward render."""
