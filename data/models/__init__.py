"""The shipped models, as a package (``taxpose_models``) so that they travel with a wheel install.

``taxpose_cli.checkpoint.models_dir`` finds this folder through ``importlib.resources``; in a checkout
it is ``data/models/``. ``$TAXPOSE_MODELS`` overrides it.
"""
