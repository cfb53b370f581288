"""§2.4 of the paper: the light source's position from shadow lines and planes, refined in the
photographs."""
