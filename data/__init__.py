"""The data the commands read by default, installed as the package ``intersection_data``.

The repository keeps it in the top-level ``data/`` directory (``intersection_data`` beside it is a link
to it, so that a checkout imports it without being installed); the wheel carries it as package data.
Code finds it with ``importlib.resources`` (:func:`training.dataset.format.shipped_data_root`):

- ``nash/``: the certified Nash data set (manifest, cases, stored start sets, the test split's
  value-gradient targets);
- ``visited/``, ``visited_costate_nets/``, ``visited_gradient_nets/``: the visited-state test sets,
  drawn from the play of the first networks (fitted on the t = 0 grid), of the networks whose gradients
  were fitted to the co-states, and of those fitted to the value gradients.

The commands never write here: their outputs default to directories under the working directory.
"""
