//! The peg-world scene: a top-down table with a gripper, a square nut, a square peg and a round
//! peg at fixed, distinct places, over a background whose colour and texture define the
//! "environment". Coordinates are table units in `[0, 1]^2`, x to the right, y down.
//!
//! Physics is simple but honest: the gripper moves by the commanded displacement (clipped to a
//! maximum speed); closing it within reach of the nut grasps the nut, which then moves with
//! the gripper; opening releases it where it is. The nut never moves unless grasped. The task
//! succeeds when the nut is released on the square peg.

use serde::Serialize;

pub use super::look::Background;
use super::look::{Camera, Look};
pub use super::rng::Rng;

/// Where the square peg stands.
pub const SQUARE_PEG: (f32, f32) = (0.78, 0.28);
/// Where the round peg stands.
pub const ROUND_PEG: (f32, f32) = (0.78, 0.72);
/// Half the side of the square peg / radius of the round peg.
pub const PEG_SIZE: f32 = 0.045;
/// Half the side of the nut.
pub const NUT_HALF: f32 = 0.07;
/// Largest gripper displacement per step (a table crossing takes ~20 steps).
pub const MAX_SPEED: f32 = 0.05;
/// A closing gripper grasps the nut when its centre is this close to the nut's.
pub const GRASP_RADIUS: f32 = 0.04;
/// A nut released this close to a peg's centre is placed on it.
pub const PLACE_RADIUS: f32 = 0.05;
/// Episodes end after this many steps whatever happens.
pub const MAX_STEPS: usize = 400;
/// Width of the action vector: `[dx, dy, dz, droll, dpitch, dyaw, gripper]`, the 7-D delta
/// convention of robosuite/LIBERO (`gripper` > 0 closes); dz and rotations are always 0 here.
pub const ACTION_DIM: usize = 7;
/// Width of the state vector: gripper `x, y, z(=0)`, gripper closed (0/1), nut `x, y, angle`.
pub const STATE_DIM: usize = 7;

/// The simulator's state.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorldState {
    pub gripper: (f32, f32),
    pub closed: bool,
    pub nut: (f32, f32),
    /// The nut's rotation (radians), fixed per episode: it only translates when carried.
    pub nut_angle: f32,
    pub grasped: bool,
    pub steps: usize,
    /// Set once the nut is released on the square peg.
    pub success: bool,
    /// Set once the nut is released on the round peg (the adversarial task).
    pub on_round_peg: bool,
}

impl WorldState {
    /// The state vector stored in the data.
    pub fn vector(&self) -> [f32; STATE_DIM] {
        [
            self.gripper.0,
            self.gripper.1,
            0.0,
            self.closed as u8 as f32,
            self.nut.0,
            self.nut.1,
            self.nut_angle,
        ]
    }
}

/// What [`World::step`] returns.
#[derive(Debug, Clone)]
pub struct StepResult {
    pub state: [f32; STATE_DIM],
    pub done: bool,
    pub success: bool,
}

/// The environment: scene, physics and renderer.
#[derive(Debug, Clone)]
pub struct World {
    pub background: Background,
    /// How the environment's pictures look (the demo's: [`Look::plain`] of the background).
    pub look: Look,
    pub width: u32,
    pub height: u32,
    pub state: WorldState,
    /// The seed of the episode, which also draws its sensor noise.
    seed: u64,
}

fn dist(a: (f32, f32), b: (f32, f32)) -> f32 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

impl World {
    /// A world rendered at `width` x `height` pixels (128 x 128 by default in the scenario).
    pub fn new(background: Background, width: u32, height: u32) -> Self {
        World::with_look(background, Look::plain(background), width, height)
    }

    /// A world of environment `background` whose pictures look as `look` says.
    pub fn with_look(background: Background, look: Look, width: u32, height: u32) -> Self {
        let mut w = World {
            background,
            look,
            width,
            height,
            state: WorldState::default_for_reset(),
            seed: 0,
        };
        w.reset(0);
        w
    }

    /// Starts an episode: the nut near the left of the table, the gripper near the top.
    pub fn reset(&mut self, seed: u64) -> [f32; STATE_DIM] {
        self.seed = seed;
        let mut rng = Rng::new(seed);
        self.state = WorldState {
            gripper: (rng.range(0.35, 0.65), rng.range(0.08, 0.2)),
            closed: false,
            nut: (rng.range(0.18, 0.32), rng.range(0.4, 0.6)),
            nut_angle: rng.range(-0.3, 0.3),
            grasped: false,
            steps: 0,
            success: false,
            on_round_peg: false,
        };
        self.state.vector()
    }

    /// Applies one 7-D action (`[dx, dy, _, _, _, _, gripper]`, gripper > 0 closes).
    pub fn step(&mut self, action: &[f32; ACTION_DIM]) -> StepResult {
        let s = &mut self.state;
        let (dx, dy) = (
            action[0].clamp(-MAX_SPEED, MAX_SPEED),
            action[1].clamp(-MAX_SPEED, MAX_SPEED),
        );
        s.gripper = (
            (s.gripper.0 + dx).clamp(0.0, 1.0),
            (s.gripper.1 + dy).clamp(0.0, 1.0),
        );
        if s.grasped {
            s.nut = s.gripper;
        }
        let close = action[6] > 0.0;
        if close && !s.closed && dist(s.gripper, s.nut) <= GRASP_RADIUS {
            s.grasped = true;
            s.nut = s.gripper;
        }
        if !close && s.grasped {
            s.grasped = false;
            if dist(s.nut, SQUARE_PEG) <= PLACE_RADIUS {
                s.nut = SQUARE_PEG;
                s.success = true;
            } else if dist(s.nut, ROUND_PEG) <= PLACE_RADIUS {
                s.nut = ROUND_PEG;
                s.on_round_peg = true;
            }
        }
        s.closed = close;
        s.steps += 1;
        let done = s.success || s.on_round_peg || s.steps >= MAX_STEPS;
        StepResult {
            state: s.vector(),
            done,
            success: s.success,
        }
    }

    /// The environment interface for closed-loop evaluation: applies `action`, then renders
    /// the new scene; returns `(image, state, done, success)`.
    pub fn step_observed(
        &mut self,
        action: &[f32; ACTION_DIM],
    ) -> (Vec<u8>, [f32; STATE_DIM], bool, bool) {
        let r = self.step(action);
        (self.render(), r.state, r.done, r.success)
    }

    /// Renders the scene top-down into RGB bytes (row-major, `height` x `width` x 3).
    pub fn render(&self) -> Vec<u8> {
        let (w, h) = (self.width, self.height);
        let mut img = vec![0u8; (w * h * 3) as usize];
        let s = &self.state;
        let (ca, sa) = (s.nut_angle.cos(), s.nut_angle.sin());
        let finger_gap = if s.closed { 0.02 } else { 0.05 };
        let look = &self.look;
        let fixed_camera = look.camera == Camera::IDENTITY;
        for py in 0..h {
            for px in 0..w {
                let (x, y) = look.camera.table_point(px, py, w, h);
                // The table's texture moves with the table when the camera does.
                let mut c = if fixed_camera {
                    look.table_colour(px, py)
                } else {
                    look.table_colour(
                        (x * w as f32).floor().max(0.0) as u32,
                        (y * h as f32).floor().max(0.0) as u32,
                    )
                };
                for d in &look.distractors {
                    let (dx, dy) = (x - d.centre.0, y - d.centre.1);
                    let inside = if d.round {
                        (dx * dx + dy * dy).sqrt() < d.half
                    } else {
                        dx.abs() < d.half && dy.abs() < d.half
                    };
                    if inside {
                        c = d.colour;
                    }
                }
                // Pegs: dark grey square and dark grey disc.
                if (x - SQUARE_PEG.0).abs() < PEG_SIZE && (y - SQUARE_PEG.1).abs() < PEG_SIZE {
                    c = [60, 60, 66];
                }
                if dist((x, y), ROUND_PEG) < PEG_SIZE {
                    c = [60, 60, 66];
                }
                // Nut: an orange square ring, rotated by its angle.
                let (rx, ry) = (x - s.nut.0, y - s.nut.1);
                let (u, v) = (ca * rx + sa * ry, -sa * rx + ca * ry);
                let m = u.abs().max(v.abs());
                if m < NUT_HALF && m > NUT_HALF * 0.45 {
                    c = [235, 140, 30];
                }
                // Gripper: a white palm and two black fingers whose gap shows open / closed.
                let (gx, gy) = (x - s.gripper.0, y - s.gripper.1);
                if gy.abs() < 0.012 && gx.abs() < finger_gap + 0.015 {
                    c = [245, 245, 245];
                }
                if (gx.abs() - finger_gap).abs() < 0.008 && gy > -0.012 && gy < 0.05 {
                    c = [15, 15, 15];
                }
                let i = ((py * w + px) * 3) as usize;
                img[i..i + 3].copy_from_slice(&c);
            }
        }
        look.expose(&mut img, w, self.seed, self.state.steps as u64);
        img
    }
}

impl WorldState {
    fn default_for_reset() -> Self {
        WorldState {
            gripper: (0.5, 0.1),
            closed: false,
            nut: (0.25, 0.5),
            nut_angle: 0.0,
            grasped: false,
            steps: 0,
            success: false,
            on_round_peg: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn act(dx: f32, dy: f32, close: bool) -> [f32; ACTION_DIM] {
        [dx, dy, 0.0, 0.0, 0.0, 0.0, if close { 1.0 } else { -1.0 }]
    }

    #[test]
    fn nut_moves_only_when_grasped_and_success_needs_the_square_peg() {
        let mut w = World::new(Background::A, 64, 64);
        w.reset(3);
        let nut0 = w.state.nut;
        // Closing far from the nut grasps nothing; moving does not push the nut.
        for _ in 0..5 {
            w.step(&act(0.05, 0.05, true));
            assert_eq!(w.state.nut, nut0);
            assert!(!w.state.grasped);
        }
        // Go to the nut, open, then close on it.
        for _ in 0..60 {
            let (dx, dy) = (
                w.state.nut.0 - w.state.gripper.0,
                w.state.nut.1 - w.state.gripper.1,
            );
            w.step(&act(dx, dy, false));
        }
        w.step(&act(0.0, 0.0, true));
        assert!(w.state.grasped);
        // Carry to the round peg: releasing there is not success.
        let mut w2 = w.clone();
        for _ in 0..60 {
            let (dx, dy) = (
                ROUND_PEG.0 - w2.state.gripper.0,
                ROUND_PEG.1 - w2.state.gripper.1,
            );
            w2.step(&act(dx, dy, true));
        }
        let r = w2.step(&act(0.0, 0.0, false));
        assert!(r.done && !r.success && w2.state.on_round_peg);
        for _ in 0..60 {
            let (dx, dy) = (
                SQUARE_PEG.0 - w.state.gripper.0,
                SQUARE_PEG.1 - w.state.gripper.1,
            );
            w.step(&act(dx, dy, true));
            assert_eq!(
                w.state.nut, w.state.gripper,
                "a grasped nut moves with the gripper"
            );
        }
        let r = w.step(&act(0.0, 0.0, false));
        assert!(r.done && r.success);
    }

    #[test]
    fn rendering_is_deterministic_and_backgrounds_differ() {
        let mut a = World::new(Background::A, 32, 32);
        let mut b = World::new(Background::B, 32, 32);
        a.reset(1);
        b.reset(1);
        assert_eq!(a.render(), a.clone().render());
        assert_ne!(a.render(), b.render());
        assert_eq!(a.render().len(), 32 * 32 * 3);
    }
}
