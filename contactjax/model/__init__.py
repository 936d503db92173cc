"""contactjax.model: the autoencoder, the contact-gated latent dynamics and the losses.

Modules (one concern each):
  autoencoder.py  encoder ψ (K RGB-D frames -> x_m, x_e) and the shared decoder φ (eq. 12-13)
  dynamics.py     contact classifier ĉ, gated residual vector field (eq. 11), black-box baseline
  model.py        ModelSpec (static) + params: init / encode / decode / contact / rollout (eq. 18)
  losses.py       eqs. 14-16 and 19 on arrays; `loss_terms` (eq. 20's terms) on a data Batch
  api.py          the public Model pytree and functions re-exported by `contactjax`

Design decisions (each module's docstring gives the details):
- Latents: x_m and x_e have the same size (ModelConfig.latent_dim) so that one decoder serves
  both (eq. 13). x is stored as one vector [..., 2d], x_m first.
- Encoder input normalisation is fixed (rgb -> 2 rgb - 1, depth -> (d - depth_center) /
  depth_scale), recorded in the ModelConfig, so a checkpoint is self-describing.
- Losses are means (per pixel, per time, per latent component) so weights transfer across
  image sizes, horizons and latent sizes; cross-entropies are computed from logits
  (softplus(z) - y z), never from clipped probabilities.
- The rollout integrates with contactjax.ode.solve_controls, u held on every frame interval
  (the solver restarts at each control switch); a batch is one ODE system.
- L^d (eq. 19) defaults to the proposal's literal form: gradients reach the encoder through both
  the rollout's start x(t_0) and the targets x(t_1..t_H) (ModelConfig.rollout_target="grad",
  rollout_scale="none"). Latent collapse is resisted by the decoder terms (φ must reconstruct
  masks and flows from the latents); ModelConfig.rollout_scale="variance" divides L^d by the
  stop-gradient variance of the targets (then shrinking the latents no longer lowers L^d) and
  rollout_target="stop" freezes the targets. The trainer measures which works best.
- The gate ĉ inside the vector field receives gradients from L^d by default
  (ModelConfig.gate_grad="full", the proposal's joint training); "stop" trains ĉ by L^c only.
- L^c reaches the encoder by default (ModelConfig.contact_grad="full", the proposal); "stop"
  trains ĉ on stop-gradient latents, so only the reconstruction and rollout terms shape them.
  Both presets use "stop": with "full" the classifier over-fits (experiments/RESULTS.md).
- The black-box baseline's hidden width is chosen so that its vector field has as many
  parameters as the residual model's vector field including the classifier (within ~1%).
"""
