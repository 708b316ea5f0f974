"""The recipes: runnable scripts (``python recipes/sft.py``) whose configs are importable from a checkout
(``from recipes.sft import SFTConfig``, with the checkout's root on ``sys.path``); presets live in
``recipes/configs/<recipe>/*.yaml``. They are not part of the installed ``dial_trl`` package."""
