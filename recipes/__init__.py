"""The recipes: runnable scripts (``python recipes/sft.py``) whose configs are importable
(``from recipes.sft import SFTConfig``); presets live in ``recipes/configs/<recipe>/*.yaml``."""
