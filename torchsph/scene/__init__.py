"""Scenes as data: ``Scene`` and ``SolverSettings`` (``scene``), the particle samplers (``sampling``,
``assemble``), map walls as data (``map_walls``) and scene files (``files``). No solver and no case:
``torchsph.integrate.setup.build_step`` makes a scene's step, ``torchsph.cases`` builds the scenes."""
