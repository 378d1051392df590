"""The ``hilobc`` command line, one module per command group (:mod:`hilobc.cli` is the entry
point). A face over the workflow layer: commands parse, call a service, and print."""
