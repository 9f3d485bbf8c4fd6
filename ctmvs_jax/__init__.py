"""ctmvs_jax: CT-MVSNet in JAX/Flax."""
