"""Independent PyTorch re-statements of the authors' networks: the reference the parity tests and the
benchmarks compare the JAX package against.

Contract: nothing here imports ``rae_nwm_jax`` (an independent statement of the networks, so a shared
mistake cannot hide); the modules need ``torch`` (and ``transformers`` for ``rae_decoder`` and
``dreamsim_ensemble``), which only the ``test`` extra installs (``pip install -e '.[test]'``). The
package ships in the wheel beside ``rae_nwm_jax``; importing ``rae_nwm_reference`` itself needs
nothing, its submodules need torch.

- ``cdit_dh``: CDiT-DH (CDiT-B/2 + DDT head), the reference state-dict keys (``randomize_``: every
  tensor random);
- ``rae_decoder``: the RAE decoder from transformers' ``ViTMAELayer``;
- ``dreamsim_ensemble``, ``inception_v3``, ``lpips_alexnet``, ``midas_dpt``: the metric networks
  with their checkpoints' key names.

Written from docs/protocol.md#rae-decoder, docs/protocol.md#transition-model, docs/protocol.md#ddt-head,
docs/protocol.md#dynamics-conditioning and docs/conversion.md#state-dict-keys, channels-first like
the authors' code, with exactly the reference state-dict keys and shapes.
"""
