//! Xsens segment positions (cm, world frame: x forward, y left, z up) of the synthetic wearer.
//!
//! The legs stand still; the upper body leans by the torso roll and turns by the torso yaw about
//! the pelvis. The right arm reaches along the wrist direction; the right hand's finger segments
//! point that way and curl with the closure. The left arm and hand rest.

use super::world::{State, Subject};
use crate::data::layout::{HAND_BASE, N_SEGMENTS};

type V3 = [f64; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: V3, k: f64) -> V3 {
    [a[0] * k, a[1] * k, a[2] * k]
}
fn rot_z(p: V3, a: f64) -> V3 {
    let (s, c) = a.sin_cos();
    [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]
}
fn rot_x(p: V3, a: f64) -> V3 {
    let (s, c) = a.sin_cos();
    [p[0], c * p[1] - s * p[2], s * p[1] + c * p[2]]
}

/// Body segment offsets of an average adult standing, in the order of
/// [`crate::data::layout::BODY_SEGMENTS`]; the arms are placed per state.
const BODY: [V3; 23] = [
    [0.0, 0.0, 100.0],   // Pelvis
    [0.0, 0.0, 108.0],   // L5
    [0.0, 0.0, 116.0],   // L3
    [0.0, 0.0, 124.0],   // T12
    [0.0, 0.0, 134.0],   // T8
    [1.0, 0.0, 150.0],   // Neck
    [3.0, 0.0, 162.0],   // Head
    [0.0, -17.0, 145.0], // Right Shoulder
    [0.0, -20.0, 140.0], // Right Upper Arm
    [0.0, 0.0, 0.0],     // Right Forearm (per state)
    [0.0, 0.0, 0.0],     // Right Hand (per state)
    [0.0, 17.0, 145.0],  // Left Shoulder
    [0.0, 20.0, 140.0],  // Left Upper Arm
    [12.0, 22.0, 116.0], // Left Forearm (resting)
    [28.0, 18.0, 104.0], // Left Hand (resting)
    [0.0, -9.0, 95.0],   // Right Upper Leg
    [0.0, -10.0, 52.0],  // Right Lower Leg
    [3.0, -10.0, 8.0],   // Right Foot
    [15.0, -10.0, 2.0],  // Right Toe
    [0.0, 9.0, 95.0],    // Left Upper Leg
    [0.0, 10.0, 52.0],   // Left Lower Leg
    [3.0, 10.0, 8.0],    // Left Foot
    [15.0, 10.0, 2.0],   // Left Toe
];
/// Upper-body segments: they lean and turn with the torso.
const UPPER_BODY: std::ops::Range<usize> = 1..15;
const PELVIS_HEIGHT: f64 = 100.0;

/// Unit vector of azimuth `az`, elevation `el`.
fn direction(az: f64, el: f64) -> V3 {
    [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
}

/// The 20 finger segments of a hand at `carpus`, pointing along `dir` with the palm facing
/// down, fingers curled by `closure`.
fn hand(carpus: V3, dir: V3, closure: f64, k: f64) -> [V3; 20] {
    let up = [0.0, 0.0, 1.0];
    // Lateral axis of the hand (towards the thumb for the right hand) and its palm normal.
    let lat = {
        let l = [
            up[1] * dir[2] - up[2] * dir[1],
            up[2] * dir[0] - up[0] * dir[2],
            up[0] * dir[1] - up[1] * dir[0],
        ];
        let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt().max(1e-9);
        scale(l, 1.0 / n)
    };
    let down = [
        dir[1] * lat[2] - dir[2] * lat[1],
        dir[2] * lat[0] - dir[0] * lat[2],
        dir[0] * lat[1] - dir[1] * lat[0],
    ];
    let curl = closure * std::f64::consts::FRAC_PI_2 * 0.9;
    // Each phalanx bends by `curl` more than the last, from the finger's own axis to the palm.
    let bend = |j: usize| {
        let a = curl * j as f64;
        add(scale(dir, a.cos()), scale(down, -a.sin()))
    };
    let mut out = [[0.0; 3]; 20];
    out[0] = carpus;
    // Thumb: metacarpal, proximal, distal.
    let mut p = add(carpus, add(scale(dir, 2.5 * k), scale(lat, 2.5 * k)));
    out[1] = p;
    for (j, len) in [(1usize, 3.0), (2, 2.5)] {
        p = add(p, scale(add(scale(bend(j), 0.6), scale(lat, 0.4)), len * k));
        out[1 + j] = p;
    }
    // Index to pinky: metacarpal, proximal, middle, distal.
    for f in 0..4 {
        let offset = (1.5 - f as f64) * 1.9 * k;
        let mut p = add(carpus, add(scale(dir, 8.0 * k), scale(lat, offset)));
        let base = 4 + 4 * f;
        out[base] = p;
        for (j, len) in [(1usize, 4.0), (2, 2.6), (3, 2.0)] {
            p = add(p, scale(bend(j), len * k));
            out[base + j] = p;
        }
    }
    out
}

/// All 63 segment positions.
pub fn segments(s: &State, subject: &Subject) -> [V3; N_SEGMENTS] {
    let k = subject.scale;
    let mut out = [[0.0; 3]; N_SEGMENTS];
    for (i, p) in BODY.iter().enumerate() {
        out[i] = scale(*p, k);
    }
    // Right arm: shoulder to hand along the wrist direction, elbow below the midpoint.
    let hand_dir_body = direction(s.hand_yaw * 0.8, s.hand_pitch * 0.8 - 0.35);
    let shoulder = out[8];
    let hand_pos = add(shoulder, scale(hand_dir_body, 55.0 * k));
    let elbow = add(scale(add(shoulder, hand_pos), 0.5), [0.0, 0.0, -8.0 * k]);
    out[9] = elbow;
    out[10] = hand_pos;
    // The upper body leans (roll about the forward axis) and turns (yaw) about the pelvis.
    let pelvis = [0.0, 0.0, PELVIS_HEIGHT * k];
    let pose = |p: V3| {
        let rel = add(p, scale(pelvis, -1.0));
        add(rot_z(rot_x(rel, s.roll), s.yaw), pelvis)
    };
    for i in UPPER_BODY {
        out[i] = pose(out[i]);
    }
    let right_dir = direction(s.yaw + s.hand_yaw, s.hand_pitch);
    let left_dir = direction(s.yaw + 0.3, -0.6);
    let hands = [(HAND_BASE[0], out[14], left_dir, 0.25), (HAND_BASE[1], out[10], right_dir, s.closure)];
    for (base, carpus, dir, closure) in hands {
        for (j, p) in hand(carpus, dir, closure, k).into_iter().enumerate() {
            out[base + j] = p;
        }
    }
    out
}

/// The centre of mass: near the pelvis, shifted slightly by the lean.
pub fn centre_of_mass(s: &State, subject: &Subject) -> V3 {
    let k = subject.scale;
    [2.0 * k * s.yaw.sin(), -6.0 * k * s.roll.sin(), 97.0 * k]
}
