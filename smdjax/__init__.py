"""smdjax: Sparse Meets Dense correspondence-guided rigid-deformable manipulation in JAX/Warp.

Submodules (one paper concept each): ``geometry``, ``sparse`` (C_sparse), ``costs`` (c_pos,
c_ori), ``sim`` (Newton and MJX rollouts), ``optim`` (gradient optimiser), ``dense`` (C_dense),
``planning`` (stage decomposition), ``tasks`` (registry), ``pipeline`` (one episode).
Importing the package does no work: backends load Warp/MuJoCo on first use.
"""

__version__ = "0.1.0"
