"""The PocketDP3 network, free of LeRobot's policy machinery.

Call tree: ``PocketDP3Policy`` (``modeling_pocketdp3``) -> :class:`~.model.PocketDP3Model` ->
(:class:`~.encoder.ObservationEncoder` -> :class:`~.encoder.PointCloudEncoder`, :class:`~.encoder.StateEncoder`;
:class:`~.mixer.DiffusionMixer` -> :class:`~.mixer.MixerBlock`, or an ablation denoiser of :mod:`.ablations`).

Modules: :mod:`.layers` (building blocks the denoisers share), :mod:`.encoder` (observation encoder),
:mod:`.mixer` (the Diffusion Mixer), :mod:`.ablations` (the paper's ablation denoisers), :mod:`.sampler` (noise
schedule, DDIM steps, noise draws), :mod:`.model` (encoder + denoiser + loss + sampling loop), :mod:`.inference`
(the observation history and the compiled programs of a running episode), :mod:`.checks` (input checks).

Shapes: B batch, T observation steps, N points, C point channels, S state dim, H horizon, A action dim,
D hidden size, G condition size.
"""
