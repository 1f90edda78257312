"""Episodes with every service its own process: the process launcher (:mod:`.launcher`), the
streams an evaluating process records (:mod:`.streams`), one evaluated episode
(:mod:`.episode`, ``comply eval``), and the commands built on it: ``up``, ``demo``, ``collect``,
``learn``, ``sample``, ``robustness``, ``report``."""
