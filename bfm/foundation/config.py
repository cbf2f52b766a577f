"""Typed configuration of the BFM's distillation: the DAgger update, the mask curriculum, the whole run."""

from __future__ import annotations

import dataclasses
from typing import Literal

from bfm.configs import RunConfig
from bfm.foundation.cvae import CVAEConfig
from bfm.proxy.config import MiningConfig
from bfm.sim.env import EnvConfig


@dataclasses.dataclass(frozen=True)
class MaskCurriculumConfig:
    """How masks are drawn. ``bernoulli`` is the paper's BFM; ``fixed`` gives a specialist (one mode's mask
    always); ``hover`` is HOVER's two-stage strategy (a mode first, then each of its elements kept with
    probability p), the baselines of the paper's tables."""

    strategy: Literal["bernoulli", "fixed", "hover"] = "bernoulli"
    mode: str = "tracking"  # the specialist's mode (strategy "fixed")
    hover_modes: tuple[str, ...] = ("tracking", "vr", "locomotion", "root_only", "keypoints_only", "joints_only")
    initial_p: float = 1.0
    final_p: float = 0.5
    decay: float = 0.9  # p <- final + (p - final) * decay on each iteration above the threshold
    episode_length_threshold: float = 100.0  # control steps (2 s)
    empty_mask_prob: float = 0.05
    # Share of "bernoulli" episodes that get a named mode's whole mask instead of a Bernoulli draw, the mode
    # chosen by ``named_mode_weights``. At p = 0.5 a Bernoulli mask over the interface's elements is almost
    # never a mode the studio deploys (full tracking, three-point VR, a velocity command), so those inputs
    # would stay off the training distribution; MaskedMimic likewise samples structured masks beside random
    # ones. 0 is the paper's pure Bernoulli masks. Full tracking weighs most: it is the mode whose bar is the
    # teacher's own, and the prior's path learned it fast when its episodes were many (a fixed set of
    # full-mask states: prior-path loss 6.6 -> 2.6 in 600 minibatch steps, below the encoder path's 3.5).
    named_mode_prob: float = 0.6
    named_modes: tuple[str, ...] = ("tracking", "vr", "locomotion", "keypoints_only", "root_only")  # the modes drawn
    # Their relative odds. VR and locomotion weigh 2: at 1 each, their shares of clips done without a fall
    # went from 0.86 to 0.57 (VR) and 0.79 (locomotion) as standing, entry and retimed takes came to 37% of
    # the episode starts, while full tracking held. Full tracking weighs 6 with named_mode_prob 0.6 (30% of
    # the drawn masks, VR and locomotion 10% each as before): at 4 and 0.5 (20%), as the standing, entry,
    # retimed and strided takes came to 54% of the starts, full tracking of the train clips fell from 0.68
    # to 0.64 of the clips tracked with randomisation (iterations 2025 and 7125) and its MPKPE rose 77.6 to 86.4.
    named_mode_weights: tuple[float, ...] = (6.0, 2.0, 2.0, 1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class DAggerConfig:
    num_steps_per_env: int = 24  # control steps each world collects per iteration
    # Passes over each iteration's samples. One: the deployed path's error on states of episodes it never
    # trained on is bound by fresh samples, not by passes. From iteration 7525, 1200 minibatch steps on one
    # buffer of 245 k samples raised its loss on 123 k samples of other episodes from 2.67 to 2.82 (rate
    # 1e-4) and to 3.07 (3e-4) while its loss on the buffer fell. From iteration 7150, one core each for 37
    # min: one pass took 2.45 M samples and three 1.52 M, and the deployed path's loss on those 123 k
    # samples went from 2.557 to 2.523 and 2.554. On both cores an iteration takes 3.0 s instead of 3.9.
    num_learning_epochs: int = 1
    num_mini_batches: int = 4  # minibatches per pass
    # Adam's rate; 1e-3 learned about 1.3x faster per step than 3e-4 on the deployed path's regression.
    learning_rate: float = 6.0e-4
    # Optional linear ramp of the rate to learning_rate_final between iterations lr_ramp[0] and lr_ramp[1]:
    # at a constant 6e-4 the deployed path's loss stopped falling (1.4-1.6 from 3.7 M to 6.8 M samples)
    # while its tracking swung between 0.36 and 0.79 of the clips from one evaluation to the next.
    learning_rate_final: float | None = None
    lr_ramp: tuple[int, int] = (0, 0)  # (start, end) iterations of the rate's ramp; (0, 0): no ramp
    # Polyak average of the weights kept beside the trained ones (0: none): the deployed BFM, the mining
    # evaluations and the exported file use it, the rollouts the trained weights. Per minibatch step;
    # 0.998 averages over ~500 steps (~40 iterations, ~250 k samples).
    ema_decay: float = 0.998
    kl_weight: float = 0.01  # lambda_KL
    # Optional linear ramp of lambda_KL to kl_weight_final between iterations kl_ramp[0] and kl_ramp[1].
    # The deployed policy decodes the prior's mean, so what matters is how close rho gets to q: at
    # lambda_KL = 0.01 the KL stayed at ~13 nats and the prior path tracked at 136 mm where the posterior
    # path (and the teacher) tracked at 113 mm (measured at 3.3 M steps); a larger late lambda_KL pushes
    # the encoder's residual towards zero so the prior carries the behaviour.
    kl_weight_final: float | None = None
    kl_ramp: tuple[int, int] = (0, 0)  # (start, end) iterations of the ramp; (0, 0): no ramp
    # Share of worlds that act as the deployed BFM does (decoder on the prior's mean) while collecting; the
    # rest act on z ~ q as MaskedMimic does. With posterior-only rollouts the prior path is never on-policy:
    # it fell after 66 steps on average where the posterior path lasted 116 (measured at 3.3 M steps).
    # DAgger's point is to label the states the deployed policy visits, so most worlds visit them.
    prior_rollout_fraction: float = 0.75
    # Weight of a second DAgger term on the deployed path (decoder on the prior's mean) beside the paper's
    # on z ~ q; 0 is the paper's objective. With the iteration-14850 teacher the posterior path tracked the
    # train clips at 52 mm (the teacher: 56) and the prior path at 126 mm after 9.2 M steps (randomisation
    # off): the KL term alone did not bring the prior to the posterior's latent. Not in the paper, which
    # trains only through z ~ q; the deployed path it adds is the paper's (prior mean, then decoder).
    prior_path_weight: float = 1.0
    # Worlds whose mask says nothing of where the robot should be (a velocity command, joints only, the
    # empty mask) keep their clip's root within reference_leash (m, rad) of the robot's root place and
    # heading before every step (TrackingEnv.keep_reference_near_robot). Without it, locomotion mode fell
    # on 57% of the training clips where tracking mode fell on 29%: the teacher's label is a catch-up to
    # wherever the clip has gone, which such a goal cannot tell the student, and episodes ended on the
    # drift. With the clip put exactly on the robot every step no command made it fall, but a standing
    # robot stayed standing at 0.5 m/s (the teacher walks by catching up, and there was nothing to catch up
    # to); a leash or a lead leaves it the catching up of ordinary tracking. A choice of this project:
    # MaskedMimic-style distillations keep the reference where it is.
    place_reference: bool = True
    reference_leash: tuple[float, float] = (0.0, 0.0)  # (m, rad) a placeless clip's root may stray from its place
    # Its place: ahead of the robot's root by a velocity (reference_lead_from: what the goal asks for, a command
    # world's command else the clip's own root velocity, less the robot's) times this lead (s), its heading
    # ahead by the yaw rate times it. Then the
    # catching up the teacher's label asks for is a function of what the student sees. With a leash of
    # (0.15 m, 0.25 rad) and no lead, at iteration 8250 the command worlds were 24% of the samples and their
    # deployed-path loss on held-out episodes rose with the clip's offset from the robot, which the goal does
    # not show: median 0.21 (tracking's: 0.22) below 3 cm, 4.9 from 11 to 15 cm, 6.7 beyond (a quarter of
    # the samples each); the offset lay along the command by 0.05 m on average, 0.08 m spread. With neither
    # (the clip exactly on the robot) a standing robot stayed standing under a 0.5 m/s command.
    reference_lead_s: float = 0.2
    # The heading's lead (s), times the yaw rate's error. At 0.2 s (the place's) the teacher, led so on a turn on
    # the spot (turning_clip, randomisation off, from 3 s), turned at -0.11 told -0.5 rad/s, +0.33 told +0.5,
    # and at +0.10 told 0; the BFM learned just that (-0.12, +0.34 and +0.08 at iteration 15575). At 0.5 s:
    # -0.29, +0.36 and 0.00; at 1.0 s on the standing clip no better than 0.5 (-0.32, +0.28).
    reference_yaw_lead_s: float = 0.5
    # Bounds of that lead (m, rad). Without them, in the teacher's own episodes the fast commands' leads
    # (0.2 s x 1.3-3 m/s) put the clip 0.26-0.6 m ahead, beyond where the teacher tracks: at iteration 9475
    # the command worlds' deployed-path loss on held-out episodes had a median of 0.06 below 0.2 m/s and 1.1
    # from 0.2 to 0.6 m/s (1.7 and 2.9 under the leash), but 47 from 1.3 to 2 m/s, the encoder's path 5.8.
    # 0.15 m is the leash within which the teacher walked these commands.
    reference_lead_max: tuple[float, float] = (0.15, 0.25)
    # Worlds whose mask shows neither place nor pose (no keypoints, root place or joints: a velocity command,
    # the locomotion mode, the empty mask) move their clip's clock before every step, by at most this (s), to
    # the frame whose leg pose and velocity are nearest the robot's (TrackingEnv.rephase_reference). Such a
    # goal does not say where in its stride the clip is, so the student walks a stride of its own: in
    # locomotion mode under the clips' command tracks the learner of iteration 30025 drifted 0.1-0.3 s from
    # its clip's stride within a few seconds (the teacher on the full reference: within 0.05 s), and the
    # teacher's labels then ask for the clip's stride, which the student cannot see. Kept in step, the label
    # is the teacher's continuation of the student's own stride. Not in the paper. 0: the clip's own clock.
    # Measured, 0.04 s from iteration 30600 to 31500 (termination at 0.5 m from 31050): the locomotion mode
    # (randomisation on, 4 worlds a clip) walked 0.57 of the train clips without a fall, as the run without
    # either did at 31400, E_ang,z 0.67 both.
    reference_rephase_s: float = 0.0
    # At most this far (s) from the clip's own clock in all, about half the jogs' stride: a robot standing
    # at the start of a walk holds its clip back by no more, and then the label asks it to walk.
    reference_rephase_max_s: float = 0.3
    # What the lead multiplies: "velocity_error", the goal's velocity less the robot's (heading frame and yaw
    # rate, averaged over reference_velocity_smoothing_s), so the clip leads only while the robot is slower
    # than asked; "goal_velocity", the goal's velocity itself. The teacher, led by the goal's velocity from
    # a standing start (randomisation off, 2.5 s on), walked 20-30% faster than its clip: 1.11 m/s on the
    # forward walk's 0.89, 0.69 on the strided take's 0.53, 0.99 sideways on 0.79, and turned in place at
    # 0.93 rad/s on 0.61; the BFM learned that (0.62 m/s under a 0.5 m/s command). Led by the velocity error
    # it walked 0.90, 0.51, 0.82 and turned at 0.57, its lead 1-5 cm; with no lead at all 0.91, 0.50, 0.76,
    # but drifting in heading at 0.18 rad/s on the forward walk (0.06 led by the error).
    reference_lead_from: Literal["velocity_error", "goal_velocity"] = "velocity_error"
    reference_velocity_smoothing_s: float = 0.2  # time constant of the robot's velocity average (s)
    # Reference kicks: a world whose mask places the robot has its clip moved at random times, on average
    # reference_kick_rate times a second, by up to reference_kick_size (m on the floor, at least a third of
    # it, in any direction; rad about the clip's root), so the labels include the teacher catching up from
    # off the clip. Without them the deployed path saw such states only where it drifted by itself: on the
    # walk forward of the train split (iteration 11500, randomisation off), the clip moved 0.15 m behind or
    # to the right of the robot at 3 s left its root 200-260 mm off for the next 2 s, or it fell, where the
    # teacher was back within 30 mm after 0.6-1 s; on the unseen forward walk its root strayed 230 mm from
    # the clip's (the teacher's: 33 mm of link error in all). Not in the paper; 0 turns them off.
    reference_kick_rate: float = 0.25
    reference_kick_size: tuple[float, float] = (0.15, 0.15)  # (m, rad) the largest kick: on the floor, about the root
    # A kick spread over this long (s): the clip drifts from the robot at a steady rate, as an unseen take that
    # moves faster or slower than the student expects draws away. On the test split's walk forward the
    # deployed path fell 0.2-0.3 m behind its clip while speeding up and the backward jog 0.5 m, where the
    # teacher kept within 0.04 and 0.17 m. 0: at once.
    reference_kick_duration_s: float = 0.0
    # Scale c (in the squared error's units) of a pseudo-Huber loss on each sample's squared action error e,
    # 2c (sqrt(1 + e / c) - 1): e below c counts as e, far above as 2 sqrt(c e), so a sample's pull grows with
    # its error's norm rather than its square. None: the plain squared error. The errors are heavy-tailed:
    # at iteration 8250, on 123 k samples of episodes it had not trained on, the deployed path's top 5% of
    # samples carried 52% of its squared loss, most of it under the empty mask (2% of the samples, 24% of the
    # loss; the teacher tracks a clip the student is not shown) and the locomotion mask (31%, 58%). Fitting
    # one quarter of those worlds from the run's weights and Adam state, 120 minibatch steps: the deployed
    # path's loss on the other worlds' full-mask samples went 0.469 -> 0.541 squared, 0.468 at c = 0.5; on
    # their locomotion samples 0.826 -> 1.896 and 1.444. The logged losses stay the plain squared errors.
    robust_scale: float | None = 0.5
    # Weight of the velocity head's loss (BFMCVAE.velocity_head: the squared error of its estimate of the robot's
    # planar root velocity, m/s, from the prior's last hidden layer); 0 leaves the head untrained. Real
    # proprioception does not measure that velocity, and the encoder's input has it: on the unseen forward walk
    # of the test split the encoder's path tracked at 54 mm and the deployed path at 101 mm, its root 0.3 m
    # behind the clip's as the clip sped up (iteration 16500, randomisation off). A ridge read-out of the
    # velocity from the prior's last hidden layer, fit on rollouts of the train clips, missed it by 0.14 m/s
    # there, by 0.35 m/s on the same clips' later steps and by 0.42 m/s on the test clips, where the reference's
    # own velocity missed it by 0.25: the prior's features knew the train takes, not the robot's speed. Not in
    # the paper; concurrent state estimation (Ji et al., 2022) trains such a head beside a legged policy.
    velocity_weight: float = 1.0
    velocity_learning_rate: float = 1.0e-3  # Adam's rate for the velocity head alone (the networks': learning_rate)
    # Adam's rate for the prior's goal-rate branch alone (CVAEConfig.goal_rate): it starts at zero beside layers
    # trained for many iterations at the networks' late rate (1e-4), as the velocity head did.
    goal_rate_learning_rate: float = 1.0e-3
    # Share of each minibatch's samples whose proprioception history is cut to its last K frames (K drawn from
    # 1 to history_length - 1 per sample), the older frames filled with the oldest one kept, as a reset fills
    # them; the labels stay the teacher's. The full history lets the student recognise the take it is on
    # rather than read the goal: with the teacher driving, the shipped BFM's squared action error on its
    # states went from 0.23 to 2.05 on the train backward jog when its history was cut to the last 5 frames,
    # and from 10.7 to 11.3 on the test take of that jog, where the history told it nothing. 0: none.
    history_dropout: float = 0.0
    # Which samples history_dropout may cut: "all", or "placed", those whose mask says where the robot should be
    # (root place or keypoints: tracking, VR). Under a mask that does not (a velocity command, joints only, the
    # empty mask) the history is what tells the student the gait it is in. From iteration 21625 (history dropout
    # 0.5 and style variants from then on) the locomotion mode's share of train clips walked without a fall
    # went 0.86 (22000), 0.71 (23000), 0.57 (24200, 25175), randomisation off; with "placed" and styled_placed_only
    # from 25375, 0.64 at 25600, 26000 and 27000 (one clip more: not a recovery).
    history_dropout_samples: Literal["all", "placed"] = "all"
    # Std of Gaussian noise added to each rollout world's executed action (the student's action units; targets
    # move by action_scale times it), drawn afresh each control step; the labels stay the teacher's on the
    # states the noisy actions reach (DART, Laskey et al., 2017). The deployed path's per-joint error on the
    # teacher's states of the test takes is ~0.35, on the train takes ~0.09. At 0.2 from iteration 24400 the
    # distillation gap on the test takes was the same after 500 iterations (2.79 with and without), so it is
    # off. 0: the actions as decoded.
    action_noise: float = 0.0
    max_grad_norm: float = 1.0  # gradients clipped to this norm in each minibatch step
    # bf16 autocast of the update's forward pass, as for the proxy's PPO update ("auto": where oneDNN has bf16)
    mixed_precision: str = "auto"
    # The same for the rollouts' network passes (student and teacher; the env's own tensor work stays fp32)
    rollout_precision: str = "off"

    def kl_weight_at(self, iteration: int) -> float:
        return _ramp(self.kl_weight, self.kl_weight_final, self.kl_ramp, iteration)

    def learning_rate_at(self, iteration: int) -> float:
        return _ramp(self.learning_rate, self.learning_rate_final, self.lr_ramp, iteration)


def _ramp(initial: float, final: float | None, span: tuple[int, int], iteration: int) -> float:
    """``initial`` until span[0], ``final`` from span[1], linear between (``final`` None: no ramp)."""
    if final is None:
        return initial
    start, end = span
    if iteration <= start:
        return initial
    if iteration >= end:
        return final
    return initial + (final - initial) * (iteration - start) / (end - start)


@dataclasses.dataclass(frozen=True)
class BFMTrainConfig:
    env: EnvConfig = EnvConfig(num_envs=256)
    cvae: CVAEConfig = CVAEConfig()
    dagger: DAggerConfig = DAggerConfig()
    masks: MaskCurriculumConfig = MaskCurriculumConfig()
    # Hard-negative mining with narrower weight bounds than the proxy's (0.1-20): a distillation forgets what
    # it stops seeing, and the prior is judged on every clip and mode. With 0.1-20, from iteration 2400 to
    # 3200 two clips (the fall-and-get-up and the left sidestep) sat at 20 and took ~80% of the mined clips'
    # episode starts while the tracked ones sat at 0.1; from iteration 2025 to 3400 the share of clips done
    # without a fall went from 0.86 to 0.57 in VR mode and from 0.86 to 0.79 in locomotion mode.
    mining: MiningConfig = MiningConfig(min_weight=0.5, max_weight=3.0)
    split: str = "train"
    # Share of episode starts on a clip of standing still in the default pose, appended to the split's
    # clips (0: the split alone). The fetched clips have no standing take, so without it the prior never
    # saw a zero velocity command or still VR targets: in locomotion mode it fell ~2.5 s after a standing
    # start under every command, while the teacher stood 10 s on the same clip. Its sampling weight is
    # pinned to this share; hard-negative mining reweights the other clips.
    standing_share: float = 0.04
    # Share of episode starts on the split's clips of this category (motions/splits.json; "all": every
    # clip; "": none) entered from standing still (bfm.motion.transitions.standing_start), shared equally.
    # The fetched loops start mid-gait, so a standing robot given a velocity command had nothing in the
    # data to follow: it stood still under every command (0.5 m/s error at 0.5 m/s). The teacher tracks
    # all eleven such entries of the train split's moving clips, randomisation off and on.
    standing_start_share: float = 0.22
    # The turns in place too (0.16 and the walks alone before): a turn on the spot from standing came only from
    # the three turning clips' own starts, about 1% of the command episodes, and told to turn at 0.5 rad/s from
    # standing the BFM did not turn (0.00 rad/s, iteration 11500), where it walked at 0.43 m/s when told 0.5.
    # The teacher tracks their entries at 29-50 mm (randomisation off; on, 4 worlds each: all, 31-51 mm).
    standing_start_category: str = "locomotion+turning"  # whose clips are entered from standing ("all", "": none)
    # Each of those clips is entered once at each of these holds (s standing before the blend); a longer-held
    # entry's command starts 0.5 s before its blend, as the usual one's starts at once. With the usual hold
    # alone, the BFM that stood still best (iteration 12300: 0.007 m/s, 0.02 rad/s off under "stand still")
    # walked 3.1 m in 7 s when told 0.5 m/s after standing 1 s, 0.45 m in 6 s after 2 s and not at all after
    # 4 s: a robot settled under its own control and then told to go was in no episode.
    entry_holds_s: tuple[float, ...] = (0.5, 2.5)
    # How much of the clip an entry plays after its blend (s; bfm.motion.transitions.standing_start). At
    # 2.5 s, entries ended 4 s after the standing start, and so did the prior's labels on its own walk from
    # standing: under a constant 0.5 m/s command all eight worlds fell 4.36 s after each start, sped up to
    # 1.8 m/s (iteration 5650, randomisation off). 8 s covers the straight walks to near their stop.
    entry_after_s: float = 8.0
    # Episodes on those entries start standing (their first frame) and take the locomotion mode's mask with
    # this probability (else the curriculum's): drawn like any episode, a standing robot under a velocity
    # command was ~0.4% of the starts, and after 3 M samples it still stood at 0.5 m/s. With 0.15 of the
    # starts and 0.5 here (3.75% of the starts a steady command from standing), the prior walked off under
    # 0.5 m/s but sped up to 1 m/s within 2.4 s and fell (21 falls a minute at 0.5 m/s, iteration 3775).
    standing_start_locomotion_prob: float = 0.75
    # Share of locomotion-mode episodes whose velocity goal is the clip's command track (bfm.goals.
    # command_track: its heading-frame velocity and yaw rate averaged over command_window_s around each
    # frame) instead of the reference's velocity of the moment; the teacher's labels still follow the clip.
    # That is what a user's command is: steady within a stride, and given to a standing robot before it
    # moves. Trained only on the reference's velocities, which rise over an entry's blend and swing within
    # each stride, the prior stood still under a 0.5 m/s command from standing, or fell starting (27 falls
    # a minute at 0.5 m/s). One mean command per clip was no better: the fetched loops start from rest,
    # speed up and stop, so the forward walk's 0.63 m/s mean came with labels walking at 0.86 and stopping.
    # 0.75: the prior's actions under a command from standing stay close to the teacher's while the teacher
    # drives (mean |a_teacher - a_prior| 0.09-0.19) and drift off on its own states as it speeds up (0.6-1.2,
    # then a fall): DAgger's cure is more of those states, i.e. more command episodes.
    command_goal_prob: float = 0.75
    # Command switches: a command world's clip is swapped, on average command_switch_rate times a second, for
    # another clip with a steady command (drawn by the episode starts' weights), at a random time of it, the
    # robot as it is; the goal switches with it. So a robot that walked and stopped is told to turn, or one
    # walking is told to stand, as in the studio's sequences and drive page. Without them every command
    # episode had one clip: after walking 0.5 m/s for 5 s and standing 1.5 s, told to turn on the spot at 0.5
    # rad/s the BFM turned at 0.00-0.14 rad/s, where from a fresh standing start it turned at 0.24-0.55
    # (iteration 16500, randomisation off). At 0.15 a second from 16650 the turn after a walk came back (0.21-0.48
    # rad/s at 18000), but under steady commands from standing the robot surged and fell: 3.7-6.0 falls a minute
    # (0.33 at 16500), 1.0 m/s told 0.3 m/s left, 1.4 m/s told 0.5 forward turning at 0.3 (randomisation off,
    # 17000-18000). The new clip's pose starts at another phase of its gait, and the teacher's lunge to it is a
    # label of what the student cannot see. So 0 (none) by default.
    command_switch_rate: float = 0.0
    command_window_s: float = 1.0  # the command track's averaging window (s): about one stride of the walks
    # The track held for this long at a time (s) at its value mid-span: a user's command is constant for
    # seconds, where the 1 s average still moves with the clip's time. The prior read that: from standing
    # under the entry's track it walked 8 s at 0.9 m/s without a fall, and under a constant 0.81 m/s it
    # surged and fell at 6.8 s, at 0.5 m/s at 4.4 s (iteration 6000, randomisation off). 0: no hold.
    command_hold_s: float = 1.0
    # On an entry from standing, the command before this time (s from the start) is the track's value then:
    # a user gives a standing robot the walk's speed at once, where the track rises with the blend (0 to 1
    # s, still 0.08 m/s on the forward walk at 1 s, 0.81 at 2.5). Given 1.0 m/s at once, the prior lunged
    # and fell 1.12 s after every start (iteration 5650): no state had a standing robot and that command.
    entry_command_step_s: float = 2.5
    # whose clips (motions/splits.json; "a+b" for several; "all": every clip) get command goals, with the
    # standing clip and the entries, retimed and strided takes of those clips: the walks, jogs and turns in place
    command_goal_category: str = "locomotion+turning"
    # Share of episode starts on these clips of the split played faster and slower, once at each of
    # retime_factors (MotionClip.retimed), shared equally ("" entries or no clips: none). The held-out takes
    # of the train split's styles differ from theirs mostly in speed: forward walk x1.19, backward walk
    # x0.85, the jogs x1.11-1.17. The prior, distilled on the train takes alone, tracked the held-out walks
    # at 67-75 mm where the teacher does 33-57, tracked the forward jog at 129 mm and lost the backward one.
    # The teacher tracks these four at x0.85 and x1.15 (33-92 mm, randomisation off) and the walks to x1.25.
    retimed_clips: tuple[str, ...] = ("walk_forward_loop_002__A022", "walk_backward_loop_001__A022",
                                      "jog_forward_loop_003__A021", "jog_backward_loop_002__A022")
    retime_factors: tuple[float, ...] = (0.85, 1.15)  # how many times as fast each retimed take plays
    retimed_share: float = 0.10  # their share of episode starts, all together
    # Share of episode starts on these clips of the split with shorter strides at the same cadence
    # (MotionClip.strided), once at each of stride_factors, each take also entered from standing, shared
    # equally ("" entries or no clips: none). The fetched straight walks go at 0.56-0.81 m/s and nothing
    # slower but standing, so the studio's slower commands had no labels: from standing under 0.5 m/s
    # forward the prior fell 21 times a minute and its speed was 0.52 m/s off (iteration 5275), at 0.3 m/s
    # backward 6. The factors put the forward walk at 0.41-0.61 m/s, the backward at 0.33-0.5 and the
    # sidesteps at 0.28-0.55; the proxy tracks the twelve takes and their entries (randomisation off).
    strided_clips: tuple[str, ...] = ("walk_forward_loop_002__A022", "walk_backward_loop_001__A022",
                                      "walk_sideway_left_loop_002__A021", "walk_sideway_right_loop_001__A022")
    stride_factors: tuple[float, ...] = (0.5, 0.6, 0.75)  # each strided take's stride, as a share of the clip's
    # Clips of the split also strided at slow_stride_factor (take and entry, in the same share): the sideways
    # left walk steps at 0.79 m/s, so its slowest take above went at 0.40 and no label walked left at the
    # studio's 0.3 m/s; told 0.3 m/s left from standing, the BFM stepped out at 0.58-0.76 m/s and fell every 4 s
    # (iteration 11500, randomisation off), while right at 0.3 (its slowest take 0.28) it went 0.29 without.
    # The teacher tracks the left walk's x0.4 take and its entry (69 and 76 mm, randomisation off; the entry 3
    # of 4 randomised worlds); it loses the forward walk's from mid-gait and the backward walk's entry.
    slow_strided_clips: tuple[str, ...] = ("walk_sideway_left_loop_002__A021",)
    slow_stride_factor: float = 0.4  # the slow_strided_clips' extra stride, as a share of the clip's
    strided_share: float = 0.08  # their share of episode starts (takes and their entries), all together
    # Share of episode starts on turns on the spot (bfm.motion.clip.turning_clip: the default pose, its heading
    # turning at each of turning_rates after a 1 s ramp from standing), shared equally; they give command
    # goals like the standing clip. The fetched turns in place turn right only, at 0.6-1.6 rad/s for a few
    # seconds (the step-and-rotate clip not at all), and told to turn at 0.5 or 1.0 rad/s from standing the
    # BFM stood (0.00-0.01 rad/s, iteration 12300). The teacher tracks these turns 10 s to the right at 0.3-1.0
    # rad/s (38-46 mm) and to the left at 0.3 (54 mm); to the left at 0.5 it slips after 9.5 s, at 1.0 after
    # 5.7 s (randomisation off). Taken from the standing clip's share (0.10 before).
    turning_rates: tuple[float, ...] = (-0.8, -0.5, -0.3, 0.3, 0.5, 0.8)
    turning_share: float = 0.06  # the turns on the spot's share of episode starts, all together
    # Episodes on the turns on the spot take the locomotion mode's mask with this probability (else the
    # curriculum's), as the entries do: drawn like any episode, a turn on the spot under a command was 0.45% of
    # the starts (0.06 x the locomotion mode's 10% of the masks x command_goal_prob), and told to turn at 0.5
    # rad/s from standing the BFM turned at 0.30 to the left and 0.05 to the right (iteration 14900,
    # randomisation off), drifting 0.07 rad/s to the left when told to stand.
    turning_locomotion_prob: float = 0.75
    # Share of episode starts on the left-right mirrors (bfm.motion.mirror) of these clips of the split, shared
    # equally ("" entries or no clips: none): a second take of each motion, in another style, where the split
    # has one take of each. The deployed path tracked the train takes of the walks at 31-47 mm and the test
    # split's takes of the same motions by other performers at 55-73 mm (the teacher: 33-57), lost the
    # unseen backward jog, and its encoder's path lost it too: it had learned the takes, not the motions. The
    # teacher tracks these ten mirrors with randomisation off (19-69 mm; it trains on two of them); it loses
    # the mirrors of the left jogging arc, the fall and get-up and the 360-degree turn, and the sideways-left
    # mirror at 124 mm.
    mirrored_clips: tuple[str, ...] = ("walk_forward_loop_002__A022", "walk_backward_loop_001__A022",
                                       "jog_forward_loop_003__A021", "jog_backward_loop_002__A022",
                                       "walk_sideway_right_loop_001__A022", "arc_walk_left_loop_001__A029",
                                       "walk_arc_cw_loop_002__A046", "jog_arc_cw_loop_004__A045",
                                       "idle_turn_270_001__A048", "step_rotate_idle_000_002__A026")
    mirrored_share: float = 0.06  # the mirrors' share of episode starts, all together
    # Share of episode starts on these clips of the split played backwards in time (MotionClip.reversed), shared
    # equally ("" entries or no clips: none). Every student, the encoder's path included, loses the backward jog
    # of the test split (1.09 m/s on average, 1.87 at the 90th percentile), which the teacher tracks at 113 mm:
    # the split's one backward jog is slower (0.93 and 1.67) and the teacher loses it played faster than x1.15.
    # Reversed, the forward jog is a backward jog up to 2.4 m/s that the teacher follows for 303 of its 400
    # steps; it tracks the other three reversed takes at 47-68 mm (randomisation off). 0: none.
    reversed_clips: tuple[str, ...] = ("walk_forward_loop_002__A022", "walk_backward_loop_001__A022",
                                       "jog_forward_loop_003__A021", "jog_backward_loop_002__A022")
    reversed_share: float = 0.0  # the reversed takes' share of episode starts, all together
    # Share of episode starts on style variants of this category's clips of the split (bfm.motion.styles: arm
    # posture and swing, trunk and hip set drawn per variant; "all": every clip; "": none), styles_per_clip of each,
    # shared equally. The students learned the takes and not the motions: with the teacher driving, the shipped
    # BFM's squared action error on the teacher's states was 0.10-0.23 on the train split's walks and jogs and
    # 2.2-10.5 on the test split's takes of the same motions, which differ from them most in arm posture; the
    # train backward jog given the test take's mean arm angles raised it from 0.23 to 3.8, the teacher's tracking
    # error 58.8 to 59.7 mm. The teacher tracks 25 of 26 variants of the 13 walks, jogs and turns (24-91 mm,
    # randomisation off), on which that error was 1.8-7.3. 0: none.
    styled_category: str = "locomotion+turning"
    styles_per_clip: int = 6  # style variants of each of those clips
    # Each style variant also left-right mirrored (bfm.motion.mirror), the share split over twice the takes. The
    # fetched takes drift to one side as they go (the train backward jog 0.07-0.16 m/s to its left at speed,
    # the test take 0.13-0.17 to its right); the mirrors are of the recorded takes only, at their own pace.
    # At iteration 31800 the BFM tracked the train backward jog x1.17 and 0.14 rad bent (137 mm), not its
    # mirror (lost at step 118), nor the test take (107), where the teacher tracks all three (94, 103, 113 mm).
    styles_mirrored: bool = False
    # Range (rad) of the extra knee bend drawn per style variant, hips and ankles pitched back by half of it each
    # and the root lowered by what the feet rose (bfm.motion.styles.leg_bent). The test split's backward jog
    # stands 0.14 rad deeper in the knees than the train take; the teacher tracks the walks, jogs and sidestep
    # bent by -0.08 to +0.25 (29-68 mm, randomisation off). (0, 0): the legs as they are.
    style_leg_bend: tuple[float, float] = (0.0, 0.0)
    # Range of the speed factor drawn per style variant (MotionClip.retimed). The test takes of the walks and jogs
    # go 0.85-1.18x the speed of the train takes of the same motions, at 0.96-1.25x their cadence; the
    # retimed_clips above are played faster or slower but keep the train take's posture. (1, 1): as recorded.
    style_retime: tuple[float, float] = (1.0, 1.0)
    styled_share: float = 0.0  # the style variants' share of episode starts, all together
    # Style-variant episodes whose drawn mask says nothing of where the robot should be take the full tracking
    # mask instead: a variant's posture and pace, which such a goal does not show, would otherwise be labels that
    # differ for the same command (see history_dropout_samples for what the locomotion mode lost).
    styled_placed_only: bool = False
    # Share of episode starts on reaches from standing (bfm.motion.clip.reaching_clip: an arm or both raised to
    # a pose and held), shared equally, named "<pose>_<side>" (poses of bfm.motion.clip.REACH_POSES; sides
    # left, right, both). The fetched clips swing the arms at the sides and never raise a hand: in the studio's
    # VR mode, a right-hand target 0.4 m above the hand raised it 0.1 m and the left hand as much (iteration
    # 16500). The teacher tracks these eleven (37-72 mm, randomisation off); it loses both arms forward at
    # once. Taken from standing_share (0.06 before): the reaches stand too.
    reaching_clips: tuple[str, ...] = ("forward_low_right", "forward_low_left", "forward_low_both", "forward_right",
                                       "forward_left", "side_right", "side_left", "side_both", "across_right",
                                       "across_left", "across_both")
    reaching_share: float = 0.05
    # Episodes on the reaches take the VR mode's mask with this probability (else the curriculum's), as the
    # turns on the spot take the locomotion mode's: the VR targets are what a reach is for.
    reaching_vr_prob: float = 0.5
    # Modes whose falls, besides full tracking's, raise a clip's mining weight: each mining evaluation also
    # runs the deployed BFM in one of them, in turn, judged by falling, and a clip counts as failed if it
    # fails in either. Mining on full tracking alone never saw the clips the masked modes lose (the jogs and
    # straight walks in VR and locomotion), which all tracked with the full mask. "" entries or (): none.
    mining_masked_modes: tuple[str, ...] = ("vr", "locomotion")
    # Every this many mining evaluations (0: never) the deployed BFM also follows the studio's velocity
    # commands from standing (bfm.velocity_eval.COMMANDS, one world each, randomisation off) and the run logs
    # its falls a minute and speed error: the locomotion use that the clips' own goals do not show (told a
    # steady 0.30-0.34 m/s left it fell every 3.5 s, where it walked the strided sidestep takes' own goals).
    mining_commands_every: int = 4
    mining_commands_s: float = 10.0  # seconds each command is followed for, in those evaluations
    # Hard-negative mining of that use: each such evaluation the deployed BFM also follows, from standing, the
    # steady command (mid-clip) of each strided take and entry (strided_clips: the slow walks that the
    # studio's slowest commands ask for), one world each. A take it fell on has its share of episode starts
    # raised by mining.up, one it did not lowered by mining.down, within [mining.min_weight,
    # mining.max_weight] times its configured share; the strided takes' total share stays strided_share.
    command_mining: bool = False
    run: RunConfig = RunConfig()
