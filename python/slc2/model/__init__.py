"""The neural scene model: fields, rendering, losses and mesh extraction (see the modules)."""
