"""The engines: the fused (compiled) population, the host loop, and their parts.

Importing the package changes no global state: the persistent compilation cache is turned
on where training starts (``rlsweep.compile_cache.enable``, called by
``experiment.train_together``, through which the command line and the API train), and
the layout options are ``engine.options.EngineOptions``."""
