"""Files shipped with Intus (label tables, landmark definitions, trained weights of the open
models); read them through :func:`intus.engine.paths.resources_dir`."""
