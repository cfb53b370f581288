"""What every section shares: cameras, the goniometric, photometric files, image and mesh I/O."""
