"""What goes in and out: particle readers, meshing and mesh writers, OpenVDB, one frame's outputs, atomic writes."""
