"""The training and validation losses of the latent ensemble filters: :class:`LatentTraining`,
a base class of :class:`~filterkit.amdf.LatentEnsembleFilter` (modality dropout, the encoder
term, the loss unrolled over each window and its calibration term)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ..circular import align_angles, members_about_circular_mean
from ..draws import draw
from ..learned.layers import sampling_generator
from ..sequences import Sequences
from .latent_losses import _masked_mean, _unroll_window, _UnrollWindow, ensemble_nll
from .latent_sensors import Encoded


class LatentTraining:
    """A base class of :class:`~filterkit.amdf.LatentEnsembleFilter`: its losses, which run the
    filter's encoders, filtering steps and decoder (see the module docstring of
    :mod:`filterkit.amdf.latent`)."""

    def drop_modalities(
        self, masks: Mapping[str, Tensor], probability: float, generator: torch.Generator | None
    ) -> dict[str, Tensor]:
        """Per-sample modality dropout on masks {m: [B, T]}: each modality hidden with ``probability``
        for the whole window, never all of the available ones at a step (a random one is kept)."""
        names = list(masks)
        if probability <= 0 or len(names) < 2:
            return dict(masks)
        available = torch.stack([masks[m] for m in names], dim=-1)  # [B, T, M]
        batch, _, count = available.shape
        like = torch.empty((), device=available.device)
        dropped = draw("uniform", (batch, 1, count), like, generator) < probability
        keep = available & ~dropped
        emptied = ~keep.any(-1, keepdim=True) & available.any(-1, keepdim=True)
        scores = (
            draw("uniform", (batch, 1, count), like, generator)
            .expand_as(available)
            .masked_fill(~available, -1.0)
        )
        chosen = torch.nn.functional.one_hot(scores.argmax(-1), count).bool()
        keep = keep | (emptied & chosen)
        return {m: keep[..., i] for i, m in enumerate(names)}

    def decoded_error(self, latent: Tensor, truth: Tensor) -> Tensor:
        """Squared error [B, T] of the decoded ensemble mean: ``latent`` [B, T, E, d], ``truth``
        [B, T, D_s] (angles compared as (sin, cos) pairs: the chordal distance)."""
        decoded = self.decoder(latent).mean(dim=2)
        return (decoded - self.embedded_states(truth)).square().mean(dim=-1)

    def encoder_loss(self, encoded: Encoded, truth: Tensor) -> Tensor:
        """``sum_m ||D(s^m(y^m)) - x||^2`` over the available steps."""
        total = truth.new_zeros(())
        for name, latent in encoded.latents.items():
            total = total + _masked_mean(
                self.decoded_error(latent, truth), encoded.latent_masks[name]
            )
        return total

    def validation_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """The decoded posterior's mean squared error over every step of the windows after the
        first N (the whole window unrolled, whatever the training ``unroll``), without modality
        dropout, encoder or spread terms: the filtering error model selection should compare
        (the trainer validates with it). Trained with the paper's two-step loss, the two-step
        error keeps falling while the long-horizon error the filter is used for can rise."""
        return self.training_loss(
            batch, generator=generator, modality_dropout=0.0, posterior_error_only=True
        )

    def training_loss(
        self,
        batch: Sequences,
        *,
        generator: torch.Generator | None = None,
        encoders_only: bool = False,
        modality_dropout: float | None = None,
        posterior_error_only: bool = False,
    ) -> Tensor:
        """The paper's loss on an unroll of U filtered steps of each window.

        ``posterior_error_only`` returns the mean squared error of the decoded posterior alone,
        over the whole window (:meth:`validation_loss`: what model selection compares).

        The N true states before the first filtered step t are lifted by the auxiliary model into
        the latent window, and the filter runs steps t .. t + U - 1 on its own posteriors.
        ``L = sum_m mean_s ||D(s^m(y^m_s)) - x_s||^2 + (2 / U) sum_s (||D(f(X)) - x_s||^2 +
        ||D(X_hat) - x_s||^2)`` (squared errors averaged over state dimensions and windows; the
        decoded quantity is the mean of the decoded members; hidden modalities are left out):
        with ``config.unroll = 2`` and t drawn at random (N <= t <= W - 2) it is the paper's
        two-step loss exactly; with ``unroll=None`` (the default) t = N and U = W - N, every step
        of the window. The long unroll is what the filter faces at test time, where it runs on
        its own posteriors for hundreds of steps: trained on two steps from lifted true states
        only, the latent window drifts off what the decoder has seen and the error grows without
        bound (docs/results.md, "α-MDF learning curves"). On whole validation sequences the
        default loss is the filtering error of the whole sequence, so keeping the best validated
        model keeps the best filter. With ``config.calibration_weight`` > 0 the loss adds that
        weight times the Gaussian NLL of x_s under the decoded posterior members' sample mean
        and covariance plus a small floor (:func:`ensemble_nll`, :meth:`calibration_jitter`),
        which trains the ensemble's spread. Declared state angles enter the error terms as
        their (sin, cos) pairs (the chordal distance) and the NLL as angles, each member on the
        branch nearest the circular mean (:mod:`filterkit.circular`).
        ``modality_dropout`` (default: the config's) hides
        modalities per window. ``encoders_only`` returns the encoder term alone (for
        pre-training the encoders). Windows must hold at least N + max(U, 2) steps.
        """
        with sampling_generator(self, generator):
            unroll = self._unroll_length(batch.steps, posterior_error_only)
            window = _unroll_window(batch, self.cfg.window, unroll, self.cfg.action_dim, generator)
            clean, full = self._dropped_inputs(window, modality_dropout, generator)
            encoded = self.encode(clean, full, generator=generator)
            loss = self.encoder_loss(encoded, window.truth)
            if encoders_only:
                return loss
            decoded = self._decoded_unroll(window, encoded, generator)  # [B, U, 2, E, D_s + k]
            target = self.embedded_states(window.truth).unsqueeze(2)
            errors = (decoded.mean(dim=3) - target).square().mean(dim=-1)  # [B, U, 2]
            if posterior_error_only:
                return errors[:, :, 1].mean()
            loss = loss + errors.mean(0).sum() * (2.0 / unroll)
            if self.cfg.calibration_weight > 0:
                loss = loss + self.cfg.calibration_weight * self._calibration_nll(
                    decoded[:, :, 1], window.truth
                )
            return loss

    def _unroll_length(self, length: int, posterior_error_only: bool) -> int:
        """U, the filtered steps of each training window of ``length`` steps: ``config.unroll``,
        or every step after the first N (``unroll=None`` or ``posterior_error_only``)."""
        window = self.cfg.window
        unroll = None if posterior_error_only else self.cfg.unroll
        needed = window + (2 if unroll is None else unroll)
        if length < needed:
            raise ValueError(
                f"batch: expected windows of at least N + {'2' if unroll is None else 'unroll'}"
                f" = {needed} steps, got {length}"
            )
        return length - window if unroll is None else unroll

    def _dropped_inputs(
        self,
        window: _UnrollWindow,
        modality_dropout: float | None,
        generator: torch.Generator | None,
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The unroll's observations {m: [B, U, ...]} as the encoders read them and their masks
        {m: [B, U]}, with modalities dropped (``modality_dropout``, default: the config's) and
        the dropped steps zeroed like the masked ones."""
        clean, full, _, _ = self.prepare(window.observations, window.masks, window.actions)
        probability = self.cfg.modality_dropout if modality_dropout is None else modality_dropout
        full = self.drop_modalities(full, probability, generator)
        for name in clean:
            keep = full[name].reshape(full[name].shape + (1,) * (clean[name].dim() - 2))
            clean[name] = torch.where(
                keep,
                clean[name],
                torch.zeros((), dtype=clean[name].dtype, device=window.truth.device),
            )
        return clean, full

    def _decoded_unroll(
        self, window: _UnrollWindow, encoded: Encoded, generator: torch.Generator | None
    ) -> Tensor:
        """The filter run over the unroll from the lifted true states, on its own posteriors:
        each step's prior and posterior members decoded, [B, U, 2, E, D_s + k]."""
        belief = self.lift_states(window.lifted, generator=generator)
        filtered = []
        for s in range(window.truth.shape[1]):
            action = None if window.actions is None else window.actions[:, s]
            prior, belief, _ = self.step(belief, action, encoded.at(s), generator=generator)
            filtered.append(torch.stack([prior, belief.members], dim=1))  # [B, 2, E, d]
        return self.decoder(torch.stack(filtered, dim=1))

    def _calibration_nll(self, decoded: Tensor, truth: Tensor) -> Tensor:
        """The NLL term: ``truth`` [B, U, D_s] under the decoded posterior members [B, U, E,
        D_s + k], angles as angles, each member on the branch nearest the circular mean."""
        posterior, circular = members_about_circular_mean(
            decoded, self.cfg.state_angles, self.cfg.state_dim
        )  # [B, U, E, D_s]
        reference = align_angles(truth, circular, self.cfg.state_angles)
        return ensemble_nll(
            posterior, reference, jitter=self.calibration_jitter(posterior, reference)
        )

    def calibration_jitter(self, members: Tensor, truth: Tensor) -> Tensor:
        """The NLL term's covariance floor [D_s] (no gradient): ``config.calibration_floor``
        times each state component's mean squared error of the members' [..., E, D_s] mean
        against ``truth`` [..., D_s]. It bounds the term of a collapsed ensemble (about
        ``1 / (2 floor)`` per component) at any scale of the state, and it stays a thousandth
        of the error variance it is added to, however informative the sensors."""
        error = (members.detach().mean(dim=-2) - truth.detach()).square()
        scale = error.reshape(-1, error.shape[-1]).mean(dim=0)
        return self.cfg.calibration_floor * scale.clamp_min(torch.finfo(scale.dtype).tiny)
