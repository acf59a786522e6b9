"""Action-conditioned HunyuanVideo-1.5 world model (docs/worldmodel.md).

Modules: ``config`` (ActionConfig, action -> per-frame inputs), ``action_blocks`` (encoder, cross-attention),
``model`` (the wrapped DiT), ``weights`` (LoRA, save/load), ``conditioning`` (prompt/image/VAE inputs),
``sampler`` (few-step batched sampling), ``data`` (episode clips), ``training``, ``train_cli``
(``robocritic worldmodel train``), ``backend`` (the ``WorldModel`` loader), ``evaluate`` (held-out MSE).
Nothing is imported here, so naming the package stays torch-free.
"""
