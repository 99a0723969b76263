"""The experiment's design: the paper's constants (``paper``), a run's config and the profiles'
base configs (``config``), experiment spec files (``spec``, reading ``experiment/specs/``) and
the plan of an experiment's runs (``plan``). Pure data and arithmetic: nothing here starts a
process or reads a run."""
