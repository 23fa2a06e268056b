"""The network that imitates the NMPC: datasets, features, training (Levenberg-Marquardt, Adam).

``dataset`` reads and writes NMPC datasets, ``features`` names the inputs, ``network`` is the
trained policy's NumPy form (POLICY_DIR), ``train`` the paper's procedure, ``training`` the
optimisers (torch). Importing this package, ``dataset``, ``features`` or ``network`` does not
import torch; ``train`` and ``training`` do.
"""
