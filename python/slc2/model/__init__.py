"""The neural scene model: hash-grid + OneBlob encodings, the small MLPs, SDF volume rendering, losses, mesh."""
