"""Transfer matrices: one module per kind of measurement (DESIGN.md, "Transfer matrices")."""

#: The scenes of :mod:`.sculpture`, named here so that the experiment-file schema can
#: list them without importing the geometry (and scipy) on every command.
SCULPTURE_SCENES = ("sphere", "pinhole", "coded", "complex")
