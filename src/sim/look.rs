//! How a peg-world environment looks: the table's texture, clutter that never moves, the
//! lighting and sensor noise, and where the camera stands. A [`Scene`] sets one look for the
//! target's environment (A, which the adversarial prior shares) and one for the useful
//! prior's (B). The motion is the same in every scene, only the pictures change, so a
//! retrieval rule that keeps the useful share across scenes follows motion, not appearance.

use serde::Serialize;

use super::rng::Rng;

/// The look of the table: what distinguishes the target's environment from the prior's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Background {
    /// Warm wood-like stripes (the target environment, and the adversarial prior's).
    A,
    /// Cool blue checkerboard (the useful prior's environment).
    B,
}

impl Background {
    /// Name stored in the data (`A` / `B`).
    pub fn name(self) -> &'static str {
        match self {
            Background::A => "A",
            Background::B => "B",
        }
    }

    /// The pattern's colour at pixel `(x, y)`.
    pub fn colour(self, x: u32, y: u32) -> [u8; 3] {
        match self {
            Background::A => {
                let stripe = ((y / 6) % 2) as u8;
                let grain = ((x * 7 + y * 3) % 11) as u8;
                [
                    150 + 12 * stripe + grain,
                    100 + 8 * stripe + grain / 2,
                    60 + grain / 3,
                ]
            }
            Background::B => {
                let check = (((x / 16) + (y / 16)) % 2) as u8;
                [40 + 20 * check, 70 + 25 * check, 150 + 30 * check]
            }
        }
    }
}

/// A scene family of `flowret demo-data --scene`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Scene {
    /// The demo's scene: wood stripes (A) against a blue checkerboard (B).
    #[default]
    Peg,
    /// Fine, high-contrast random textures on both tables (camera-scale grain, the kind of
    /// texture a flow estimator turns into noise).
    Textured,
    /// Textured tables with six static distractor objects each, other ones per environment.
    Busy,
    /// The demo's tables under other light (B darker and tinted) and sensor noise on every
    /// frame of both.
    Lighting,
    /// Textured tables, the useful prior's camera shifted and zoomed in.
    Camera,
}

impl Scene {
    /// Every scene, in the order the benchmark reports them.
    pub const ALL: [Scene; 5] = [
        Scene::Peg,
        Scene::Textured,
        Scene::Busy,
        Scene::Lighting,
        Scene::Camera,
    ];

    /// The name `--scene` takes.
    pub fn name(self) -> &'static str {
        match self {
            Scene::Peg => "peg",
            Scene::Textured => "textured",
            Scene::Busy => "busy",
            Scene::Lighting => "lighting",
            Scene::Camera => "camera",
        }
    }

    /// The scene named `name`, if any.
    pub fn from_name(name: &str) -> Option<Scene> {
        Scene::ALL.into_iter().find(|s| s.name() == name)
    }

    /// How environment `env` looks in this scene.
    pub fn look(self, env: Background) -> Look {
        let plain = Look::plain(env);
        let grain = |env: Background| match env {
            Background::A => Table::Grain {
                base: [150, 105, 65],
                seed: 11,
            },
            Background::B => Table::Grain {
                base: [60, 90, 150],
                seed: 23,
            },
        };
        match self {
            Scene::Peg => plain,
            Scene::Textured => Look {
                table: grain(env),
                ..plain
            },
            Scene::Busy => Look {
                table: grain(env),
                distractors: distractors(match env {
                    Background::A => 101,
                    Background::B => 202,
                }),
                ..plain
            },
            Scene::Lighting => {
                let (gain, bias) = match env {
                    Background::A => ([1.0; 3], [0.0; 3]),
                    Background::B => ([0.55, 0.6, 0.7], [35.0, 25.0, 10.0]),
                };
                Look {
                    gain,
                    bias,
                    noise_sd: LIGHTING_NOISE_SD,
                    ..plain
                }
            }
            Scene::Camera => Look {
                table: grain(env),
                camera: match env {
                    Background::A => Camera::IDENTITY,
                    Background::B => Camera {
                        shift: (0.05, -0.04),
                        zoom: 1.12,
                    },
                },
                ..plain
            },
        }
    }
}

/// Sensor noise of the lighting scene: the standard deviation, in 8-bit levels, of each
/// pixel's independent noise on every frame (a cheap camera in dim light shows 2-3% of range).
pub const LIGHTING_NOISE_SD: f32 = 6.0;

/// The table's texture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Table {
    /// The demo's environment patterns (stripes for A, a checkerboard for B).
    Pattern(Background),
    /// A base colour with grain at 1 and 4 pixels, +-48 levels.
    Grain { base: [u8; 3], seed: u32 },
}

/// A static object on the table: a square or a disc of one colour.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Distractor {
    pub centre: (f32, f32),
    pub half: f32,
    pub round: bool,
    pub colour: [u8; 3],
}

/// Where the camera stands: the table point seen at pixel `p` (in `[0, 1]^2`) is
/// `(p - 0.5) / zoom + 0.5 + shift`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Camera {
    pub shift: (f32, f32),
    pub zoom: f32,
}

impl Camera {
    /// The demo's camera: pixel and table coordinates agree.
    pub const IDENTITY: Camera = Camera {
        shift: (0.0, 0.0),
        zoom: 1.0,
    };

    /// The table point seen at pixel `(px, py)` of a `w` x `h` picture.
    pub fn table_point(&self, px: u32, py: u32, w: u32, h: u32) -> (f32, f32) {
        let (x, y) = ((px as f32 + 0.5) / w as f32, (py as f32 + 0.5) / h as f32);
        if *self == Camera::IDENTITY {
            return (x, y);
        }
        (
            (x - 0.5) / self.zoom + 0.5 + self.shift.0,
            (y - 0.5) / self.zoom + 0.5 + self.shift.1,
        )
    }
}

/// Everything about an environment's pictures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Look {
    pub table: Table,
    pub distractors: Vec<Distractor>,
    /// Per channel, the rendered colour times `gain` plus `bias` (light level and tint).
    pub gain: [f32; 3],
    pub bias: [f32; 3],
    /// Standard deviation of independent per-pixel noise on every frame, in 8-bit levels.
    pub noise_sd: f32,
    pub camera: Camera,
}

impl Look {
    /// The demo's look of environment `env`: its pattern, no clutter, no noise.
    pub fn plain(env: Background) -> Look {
        Look {
            table: Table::Pattern(env),
            distractors: vec![],
            gain: [1.0; 3],
            bias: [0.0; 3],
            noise_sd: 0.0,
            camera: Camera::IDENTITY,
        }
    }

    /// The table's colour at pixel `(px, py)` of the table's own grid (`w` x `h`).
    pub fn table_colour(&self, px: u32, py: u32) -> [u8; 3] {
        match self.table {
            Table::Pattern(env) => env.colour(px, py),
            Table::Grain { base, seed } => {
                let fine = unit_hash(px, py, seed) - 0.5;
                let coarse = unit_hash(px / 4, py / 4, seed ^ 0x9E37) - 0.5;
                let shade = GRAIN_LEVELS * (fine + coarse);
                base.map(|c| (c as f32 + shade).round().clamp(0.0, 255.0) as u8)
            }
        }
    }

    /// Applies the light and, on frame `frame` of the episode seeded `seed`, the sensor noise.
    pub fn expose(&self, img: &mut [u8], width: u32, seed: u64, frame: u64) {
        let lit = self.gain != [1.0; 3] || self.bias != [0.0; 3];
        if !lit && self.noise_sd == 0.0 {
            return;
        }
        // Uniform noise of the same standard deviation: sd * sqrt(12) wide.
        let width_of_noise = self.noise_sd * 12f32.sqrt();
        let frame_seed = (seed.wrapping_mul(0x9E37_79B9) ^ frame.wrapping_mul(0x85EB_CA6B)) as u32;
        for (i, px) in img.chunks_exact_mut(3).enumerate() {
            let (x, y) = ((i as u32) % width, (i as u32) / width);
            for (ch, v) in px.iter_mut().enumerate() {
                let mut f = *v as f32 * self.gain[ch] + self.bias[ch];
                if self.noise_sd > 0.0 {
                    f += width_of_noise * (unit_hash(x, y, frame_seed ^ (ch as u32 * 7919)) - 0.5);
                }
                *v = f.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// Half the peak-to-peak levels of the grain texture (each of its two scales spans +-24).
const GRAIN_LEVELS: f32 = 48.0;

/// Six static objects at places drawn from `seed`, off the pegs.
fn distractors(seed: u64) -> Vec<Distractor> {
    let mut rng = Rng::new(seed);
    let palette = [
        [200, 40, 40],
        [40, 170, 60],
        [230, 220, 60],
        [150, 60, 190],
        [30, 160, 200],
        [240, 240, 240],
    ];
    palette
        .iter()
        .enumerate()
        .map(|(i, &colour)| Distractor {
            centre: (rng.range(0.05, 0.6), rng.range(0.05, 0.95)),
            half: rng.range(0.03, 0.06),
            round: i % 2 == 1,
            colour,
        })
        .collect()
}

/// A hash of `(x, y, seed)` as a number in `[0, 1)`.
fn unit_hash(x: u32, y: u32, seed: u32) -> f32 {
    let mut h = (x as u64) << 32 | y as u64;
    h ^= (seed as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^= h >> 31;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_round_trip_their_names_and_the_demo_scene_is_plain() {
        for s in Scene::ALL {
            assert_eq!(Scene::from_name(s.name()), Some(s));
        }
        assert_eq!(Scene::Peg.look(Background::A), Look::plain(Background::A));
        assert_eq!(Scene::from_name("nope"), None);
    }

    #[test]
    fn the_identity_camera_sees_pixel_centres() {
        assert_eq!(
            Camera::IDENTITY.table_point(3, 5, 8, 10),
            (3.5 / 8.0, 5.5 / 10.0)
        );
        let c = Camera {
            shift: (0.1, 0.0),
            zoom: 2.0,
        };
        let (x, y) = c.table_point(0, 0, 2, 2);
        assert!((x - 0.475).abs() < 1e-6 && (y - 0.375).abs() < 1e-6);
    }

    #[test]
    fn noise_changes_every_frame_and_repeats_for_the_same_frame() {
        let look = Scene::Lighting.look(Background::A);
        let base = vec![100u8; 8 * 8 * 3];
        let frame = |f: u64| {
            let mut img = base.clone();
            look.expose(&mut img, 8, 7, f);
            img
        };
        assert_eq!(frame(1), frame(1));
        assert_ne!(frame(1), frame(2));
        let mean: f32 = frame(3).iter().map(|&v| v as f32).sum::<f32>() / base.len() as f32;
        assert!((mean - 100.0).abs() < 2.0, "{mean}");
    }
}
