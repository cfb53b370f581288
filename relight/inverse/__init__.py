"""§2.2-2.3 of the paper: inverse radiosity, the goniometric and every reflectance from one known
one."""
