//! Renders the first-person world camera from a [`State`].
//!
//! The camera sits on the head: a pixel looks along azimuth `yaw + atan(x / f)` and elevation
//! `-atan(y / f)` after the image is rotated by the torso roll. The kitchen is a panorama of
//! coloured cabinet panels above a wooden table; the object sits in the world; the hand lives in
//! the view (it moves with the body, not with the scene).

use super::world::{GRASP_THRESHOLD, State, TABLE_EL};

pub const WIDTH: usize = 160;
pub const HEIGHT: usize = 120;
/// Focal length in pixels.
pub const FOCAL: f64 = 110.0;
/// Elevation of the table's far edge: the wall is above it.
const TABLE_EDGE_EL: f64 = -0.12;
const PANEL_RAD: f64 = 0.22;
const OBJECT_RADIUS_PX: f64 = 10.0;

const PALETTE: [[u8; 3]; 8] = [
    [196, 64, 52],
    [64, 140, 196],
    [232, 196, 72],
    [92, 176, 96],
    [156, 92, 180],
    [236, 140, 60],
    [80, 84, 96],
    [200, 200, 190],
];
const SKIN: [u8; 3] = [224, 172, 136];
const OBJECT: [f64; 3] = [40.0, 210.0, 230.0];

/// An RGB image, rows of `WIDTH` pixels, 3 bytes each.
pub type Frame = Vec<u8>;

fn put(img: &mut [u8], x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < WIDTH && (y as usize) < HEIGHT {
        let i = (y as usize * WIDTH + x as usize) * 3;
        img[i..i + 3].copy_from_slice(&c);
    }
}

/// The background colour along a world direction.
fn background(az: f64, el: f64) -> [u8; 3] {
    if el > TABLE_EDGE_EL {
        let panel = ((az / PANEL_RAD).floor() as i64).rem_euclid(PALETTE.len() as i64) as usize;
        let mut c = PALETTE[panel];
        // A handle line on each panel and a dark counter edge make motion easy to see.
        let within = (az / PANEL_RAD).rem_euclid(1.0);
        if (within - 0.8).abs() < 0.04 && el > 0.05 && el < 0.25 {
            c = [30, 30, 30];
        }
        if el < TABLE_EDGE_EL + 0.03 {
            c = [60, 45, 35];
        }
        c
    } else {
        // Wood with grain that moves with the scene.
        let grain = ((az * 40.0).sin() * 0.5 + 0.5) * 18.0;
        [(150.0 + grain) as u8, (105.0 + grain * 0.6) as u8, 60]
    }
}

/// Renders one frame.
pub fn render(s: &State) -> Frame {
    let mut img = vec![0u8; WIDTH * HEIGHT * 3];
    let (cx, cy) = (WIDTH as f64 / 2.0, HEIGHT as f64 / 2.0);
    let (sr, cr) = s.roll.sin_cos();
    // Held objects darken and squash with the grip force.
    let press = if s.force > GRASP_THRESHOLD { s.force } else { 0.0 };
    let squash = 1.0 - 0.45 * press;
    let shade = 1.0 - 0.55 * press;
    let obj_color = OBJECT.map(|v| (v * shade) as u8);
    for v in 0..HEIGHT {
        for u in 0..WIDTH {
            let (px, py) = (u as f64 + 0.5 - cx, v as f64 + 0.5 - cy);
            // Undo the camera roll, then cast the ray.
            let (x, y) = (cr * px + sr * py, -sr * px + cr * py);
            let az = s.yaw + (x / FOCAL).atan();
            let el = -(y / FOCAL).atan();
            let mut c = background(az, el);
            let dx = (az - s.object_az) * FOCAL / OBJECT_RADIUS_PX;
            let dy = (el - s.object_el) * FOCAL / (OBJECT_RADIUS_PX * squash);
            if dx * dx + dy * dy <= 1.0 {
                c = obj_color;
            } else if !s.grasped && el < TABLE_EDGE_EL {
                // The object's shadow on the table.
                let sx = (az - s.object_az) * FOCAL / (OBJECT_RADIUS_PX * 1.2);
                let sy = (el - TABLE_EL + 0.09) * FOCAL / (OBJECT_RADIUS_PX * 0.4);
                if sx * sx + sy * sy <= 1.0 {
                    c = c.map(|v| v / 2);
                }
            }
            let i = (v * WIDTH + u) * 3;
            img[i..i + 3].copy_from_slice(&c);
        }
    }
    draw_hand(&mut img, s);
    img
}

/// The right hand: a palm with four fingers that shorten as the hand closes, and a thumb.
fn draw_hand(img: &mut [u8], s: &State) {
    let (cx, cy) = (WIDTH as f64 / 2.0, HEIGHT as f64 / 2.0);
    let hx = cx + FOCAL * s.hand_yaw.tan();
    let hy = cy - FOCAL * s.hand_pitch.tan() + 8.0;
    let palm = 8.0;
    let r2 = palm * palm;
    for dy in -9..=9 {
        for dx in -9..=9 {
            if (dx * dx + dy * dy) as f64 <= r2 {
                put(img, hx as i64 + dx, hy as i64 + dy, SKIN);
            }
        }
    }
    let finger_len = 13.0 * (1.0 - 0.75 * s.closure);
    for k in 0..4 {
        let fx = hx - 6.0 + 4.0 * k as f64;
        for step in 0..(finger_len as i64) {
            for w in 0..3 {
                put(img, fx as i64 + w - 1, (hy - palm) as i64 - step, SKIN);
            }
        }
    }
    let thumb_len = 9.0 * (1.0 - 0.5 * s.closure);
    for step in 0..(thumb_len as i64) {
        for w in 0..3 {
            put(img, (hx - palm) as i64 - step, hy as i64 - step / 2 + w - 1, SKIN);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::world::{Subject, World};
    use super::*;

    fn base() -> State {
        *World::new(Subject::sample(0, 1), 1).state()
    }

    fn differing_pixels(a: &Frame, b: &Frame) -> usize {
        a.chunks(3).zip(b.chunks(3)).filter(|(p, q)| p != q).count()
    }

    #[test]
    fn turning_the_torso_pans_the_whole_scene() {
        let a = base();
        let b = State { yaw: a.yaw + 0.1, ..a };
        let n = differing_pixels(&render(&a), &render(&b));
        assert!(n > WIDTH * HEIGHT / 4, "a small turn changes much of the view ({n} pixels)");
    }

    #[test]
    fn leaning_rotates_the_view() {
        let a = base();
        let b = State { roll: 0.1, ..a };
        assert!(differing_pixels(&render(&a), &render(&b)) > 500);
    }

    #[test]
    fn the_hand_moves_and_closes_without_touching_the_scene() {
        let a = State { hand_yaw: 0.2, ..base() };
        let moved = State { hand_yaw: -0.2, ..a };
        let closed = State { closure: 1.0, ..a };
        let (fa, fm, fc) = (render(&a), render(&moved), render(&closed));
        assert!(differing_pixels(&fa, &fm) > 150, "the hand moves with the wrist");
        let n = differing_pixels(&fa, &fc);
        assert!(n > 40 && n < 400, "closing changes only the fingers ({n} pixels)");
    }

    #[test]
    fn grip_force_darkens_and_squashes_a_held_object() {
        let a = base();
        let held = State { grasped: true, force: 0.5, ..a };
        let harder = State { force: 0.95, ..held };
        assert!(differing_pixels(&render(&held), &render(&harder)) > 20);
        let light = State { force: 0.2, grasped: false, ..a };
        assert_eq!(render(&a), render(&light), "force below the grasp threshold changes nothing");
    }
}
