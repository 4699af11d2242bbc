"""Files in and out: the scene loader, data paths, the paper-data reader, exported meshes and atomic writes."""
