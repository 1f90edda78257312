"""Force models offline: episode datasets (:mod:`.dataset`), training (:mod:`.train`) and the
offline metrics of ``comply model-eval`` (:mod:`.evaluate`). The model format and the network
the predictor serves live in :mod:`common.forcemodel`."""
