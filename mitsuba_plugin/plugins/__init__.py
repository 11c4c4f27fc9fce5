"""What Mitsuba loads: the emitter ``sh_envmap`` (``sh_envmap.py``) and the BSDF wrapper ``sh_bsdf``
(``sh_bsdf.py``), their per-sample walks in Dr.Jit (``drjit_warp.py``, ``drjit_product.py``), the per-variant
plugin classes (``variants.py``), the exact variances behind the automatic parameters (``variance.py``) and the
scene loaders that give ``sh_envmap`` the scene's bounds (``scene.py``). ``mitsuba_plugin.register()`` registers
the plugins."""
