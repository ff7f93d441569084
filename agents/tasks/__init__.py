"""Tasks: one package each (``swingup``: the cart-pole swing-up)."""
