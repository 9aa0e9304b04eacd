//! A scripted demonstrator: approaches the nut, grasps it, carries it to its target peg and
//! releases it, with per-episode speed, per-step noise and the pauses human demonstrations
//! have (the reason the small-motion filter exists).

use serde::Serialize;

use super::world::{Rng, WorldState, ACTION_DIM, GRASP_RADIUS, MAX_SPEED, PLACE_RADIUS};

/// Task phase of a frame, a ground-truth label for judging retrieval.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Approach,
    Grasp,
    Transport,
    Place,
}

impl Phase {
    /// Label stored in the data.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Approach => "approach",
            Phase::Grasp => "grasp",
            Phase::Transport => "transport",
            Phase::Place => "place",
        }
    }
}

/// Chance per moving step that a pause starts.
const PAUSE_PROBABILITY: f32 = 0.04;
/// Pause lengths, in steps.
const PAUSE_STEPS: (usize, usize) = (3, 9);
/// Steps the gripper stays closed and still to grasp.
const GRASP_STEPS: usize = 2;
/// Distance to the nut (approach) or the peg (transport) under which a frame is labelled
/// `grasp` / `place`.
const NEAR: f32 = 0.1;
/// Standard deviation of the per-step motion noise.
const MOTION_NOISE: f32 = 0.006;

/// The expert for one episode.
pub struct Expert {
    rng: Rng,
    target: (f32, f32),
    speed: f32,
    pause_left: usize,
    grasp_left: usize,
}

impl Expert {
    /// An expert placing on `target`, its randomness from `seed`.
    pub fn new(seed: u64, target: (f32, f32)) -> Self {
        let mut rng = Rng::new(seed.wrapping_mul(31).wrapping_add(7));
        let speed = rng.range(0.55, 1.0) * MAX_SPEED;
        Expert {
            rng,
            target,
            speed,
            pause_left: 0,
            grasp_left: GRASP_STEPS,
        }
    }

    fn toward(&mut self, from: (f32, f32), to: (f32, f32)) -> (f32, f32) {
        let (dx, dy) = (to.0 - from.0, to.1 - from.1);
        let d = (dx * dx + dy * dy).sqrt().max(1e-6);
        let step = d.min(self.speed);
        (
            dx / d * step + self.rng.normal(MOTION_NOISE),
            dy / d * step + self.rng.normal(MOTION_NOISE),
        )
    }

    /// The next action for state `s`, and the phase label of the frame it is taken in.
    pub fn act(&mut self, s: &WorldState) -> ([f32; ACTION_DIM], Phase) {
        let mut a = [0.0f32; ACTION_DIM];
        let dist =
            |p: (f32, f32), q: (f32, f32)| ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt();
        if !s.grasped {
            let d = dist(s.gripper, s.nut);
            if d <= GRASP_RADIUS * 0.6 || (s.closed && self.grasp_left < GRASP_STEPS) {
                // Close on the nut and hold still.
                self.grasp_left = self.grasp_left.saturating_sub(1);
                a[6] = 1.0;
                return (a, Phase::Grasp);
            }
            a[6] = -1.0;
            let phase = if d < NEAR {
                Phase::Grasp
            } else {
                Phase::Approach
            };
            if self.pause_left == 0
                && phase == Phase::Approach
                && self.rng.unit() < PAUSE_PROBABILITY
            {
                self.pause_left = PAUSE_STEPS.0
                    + (self.rng.next_u64() as usize) % (PAUSE_STEPS.1 - PAUSE_STEPS.0);
            }
            if self.pause_left > 0 {
                self.pause_left -= 1;
                return (a, phase);
            }
            let (dx, dy) = self.toward(s.gripper, s.nut);
            a[0] = dx;
            a[1] = dy;
            return (a, phase);
        }
        let d = dist(s.gripper, self.target);
        if d <= PLACE_RADIUS * 0.6 {
            a[6] = -1.0; // release
            return (a, Phase::Place);
        }
        a[6] = 1.0;
        let phase = if d < NEAR {
            Phase::Place
        } else {
            Phase::Transport
        };
        if self.pause_left == 0 && phase == Phase::Transport && self.rng.unit() < PAUSE_PROBABILITY
        {
            self.pause_left =
                PAUSE_STEPS.0 + (self.rng.next_u64() as usize) % (PAUSE_STEPS.1 - PAUSE_STEPS.0);
        }
        if self.pause_left > 0 {
            self.pause_left -= 1;
            return (a, phase);
        }
        let (dx, dy) = self.toward(s.gripper, self.target);
        a[0] = dx;
        a[1] = dy;
        (a, phase)
    }
}
