//! The terrain of a simulation: the base plane with holes and protrusions in cells under the
//! footholds (the paper's discrete O-type terrain, Section 3).
//!
//! Leg i's k-th foothold (k = 1 is the one it reaches in cycle 1, k = 0 is the starting
//! stance on the base plane) lies in a square cell of side `cell_mm` centred under the leg's
//! FLP-R0; its ground is `height_mm` above the base plane (negative for a hole).
//!
//! A scenario declares either these cells or a world-frame [`Ground`] (stairs, ramps, boxes,
//! holes, height maps), never both.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use wavecrab_gait::MAX_LEGS;

use crate::ground::Ground;

/// Footholds per leg the terrain describes; later ones lie on the base plane.
pub const MAX_FOOTHOLDS: usize = 256;

/// Height offsets per leg and foothold.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Terrain {
    /// Side of a foothold cell, mm.
    pub cell_mm: f64,
    /// `heights_mm[leg][k]`: ground of leg's k-th foothold relative to the base plane, mm.
    #[serde(skip)]
    pub heights_mm: Box<[[f64; MAX_FOOTHOLDS]; MAX_LEGS]>,
    /// The world-frame ground, when the scenario declares one (then there are no cells).
    pub ground: Ground,
}

impl Terrain {
    /// Flat ground.
    pub fn flat(cell_mm: f64) -> Self {
        Self { cell_mm, heights_mm: Box::new([[0.0; MAX_FOOTHOLDS]; MAX_LEGS]), ground: Ground::default() }
    }

    /// Height of leg `leg` (0-based)'s foothold `k`, mm above the base plane.
    pub fn height(&self, leg: usize, k: usize) -> f64 {
        if k == 0 || k >= MAX_FOOTHOLDS || leg >= MAX_LEGS {
            0.0
        } else {
            self.heights_mm[leg][k]
        }
    }

    /// Sets the height of leg `leg` (0-based) at footholds `ks` (all when `None`).
    pub fn set(&mut self, leg: usize, ks: Option<&[usize]>, height_mm: f64) {
        match ks {
            Some(ks) => {
                for &k in ks {
                    if k > 0 && k < MAX_FOOTHOLDS {
                        self.heights_mm[leg][k] = height_mm;
                    }
                }
            }
            None => {
                for k in 1..MAX_FOOTHOLDS {
                    self.heights_mm[leg][k] = height_mm;
                }
            }
        }
    }

    /// Adds a seeded random O-type terrain: each foothold of `legs` legs is, with
    /// probability `probability`, a hole down to `hole_max_mm` or a protrusion up to
    /// `protrusion_max_mm`, chosen uniformly.
    pub fn add_random(&mut self, legs: usize, seed: u64, probability: f64, hole_max_mm: f64, protrusion_max_mm: f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for k in 1..MAX_FOOTHOLDS {
            for leg in 0..legs {
                if rng.gen::<f64>() < probability {
                    let h = rng.gen_range(-hole_max_mm..=protrusion_max_mm);
                    self.heights_mm[leg][k] = h;
                }
            }
        }
    }
}
