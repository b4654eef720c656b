//! How much of a clip's future can the sensors explain in the synthetic world?
//!
//! For clips of 2 context and 4 future frames (the `tiny` preset's, at 16 x 16 px) it scores
//! predictors that know the world's true state: copying the last context frame; rendering the
//! state extrapolated linearly from the two context frames (what the context alone says about
//! the motion); and the same with the true future state of one part of the wearer, as a perfect
//! reading of that part's sensors would give it. Mean squared error per pixel, frames in [0, 1].
//! Then how far the view pans in a frame (percentiles) and how widely the heading spreads.
//!
//!   cargo run --release -p services --example synth_oracle -- [FPS]   (default 10)
//!
//! The frames are rendered and box-filtered to 16 x 16 here, not decoded from the MP4 that
//! `mmsim prepare` reads, so the figures differ a little from `mmsim eval`'s.
use model::metrics::mse;
use services::data::synth::{render, state_at, world};

const SIZE: usize = 16;

/// The centre square of a frame, box-filtered to `SIZE` x `SIZE`, in [0, 1].
fn small(f: &render::Frame) -> Vec<f64> {
    let (w, h) = (render::WIDTH, render::HEIGHT);
    let x0 = (w - h) / 2;
    let cell = h as f64 / SIZE as f64;
    let mut out = vec![0.0; SIZE * SIZE * 3];
    for r in 0..SIZE {
        for c in 0..SIZE {
            let (ya, yb) = ((r as f64 * cell) as usize, (((r + 1) as f64) * cell) as usize);
            let (xa, xb) = ((c as f64 * cell) as usize + x0, (((c + 1) as f64) * cell) as usize + x0);
            for ch in 0..3 {
                let mut s = 0.0;
                for y in ya..yb {
                    for x in xa..xb {
                        s += f[(y * w + x) * 3 + ch] as f64;
                    }
                }
                out[(r * SIZE + c) * 3 + ch] = s / ((yb - ya) * (xb - xa)) as f64 / 255.0;
            }
        }
    }
    out
}

/// `k` frames past `b` on the line through `a` (one frame before) and `b`.
fn lerp(a: f64, b: f64, k: f64) -> f64 {
    b + (b - a) * k
}

/// The state `k` frames past `b`, extrapolated from `a` and `b`, with the parts named in `truth`
/// taken from `t`, the true future state: "body" the torso turn and lean (body pose), "hand" the
/// wrist direction and closure (hand pose), "force" the grip and the object it holds.
fn guess(a: &world::State, b: &world::State, t: &world::State, k: f64, truth: &[&str]) -> world::State {
    let mut s = *b;
    s.yaw = lerp(a.yaw, b.yaw, k);
    s.roll = lerp(a.roll, b.roll, k);
    s.hand_yaw = lerp(a.hand_yaw, b.hand_yaw, k);
    s.hand_pitch = lerp(a.hand_pitch, b.hand_pitch, k);
    s.closure = lerp(a.closure, b.closure, k).clamp(0.0, 1.0);
    s.force = lerp(a.force, b.force, k).clamp(0.0, 1.0);
    s.object_az = lerp(a.object_az, b.object_az, k);
    s.object_el = lerp(a.object_el, b.object_el, k);
    s.grasped = s.force > world::GRASP_THRESHOLD;
    for f in truth {
        match *f {
            "body" => (s.yaw, s.roll) = (t.yaw, t.roll),
            "hand" => (s.hand_yaw, s.hand_pitch, s.closure) = (t.hand_yaw, t.hand_pitch, t.closure),
            "force" => {
                (s.force, s.grasped, s.object_az, s.object_el) =
                    (t.force, t.grasped, t.object_az, t.object_el)
            }
            _ => unreachable!(),
        }
    }
    s
}

fn main() {
    let fps: f64 =
        std::env::args().nth(1).map_or(10.0, |a| a.parse().expect("FPS: a number of frames per second"));
    let (hist, horizon) = (2usize, 4usize);
    let variants: [(&str, &[&str]); 6] = [
        ("extrapolated", &[]),
        ("+ true body", &["body"]),
        ("+ true hand", &["hand"]),
        ("+ true force/object", &["force"]),
        ("+ true hand, force", &["hand", "force"]),
        ("all true", &["body", "hand", "force"]),
    ];
    for subject in 0..6 {
        let sub = world::Subject::sample(subject, 1);
        let dur = 120.0;
        let acts = world::schedule(dur, subject, 1);
        let states = world::simulate(sub, &acts, dur, 1);
        let at = |t: f64| state_at(&states, t);
        let mut copy = 0.0;
        let mut sums = vec![0.0; variants.len()];
        let mut n = 0;
        let mut t0 = 1.0;
        while t0 + (hist + horizon) as f64 / fps < dur {
            let ctx: Vec<&world::State> = (0..hist).map(|i| at(t0 + i as f64 / fps)).collect();
            let (a, b) = (ctx[hist - 2], ctx[hist - 1]);
            let last = small(&render::render(b));
            for k in 1..=horizon {
                let t = at(t0 + (hist - 1 + k) as f64 / fps);
                let truth = small(&render::render(t));
                copy += mse(&last, &truth);
                for (v, (_, fields)) in variants.iter().enumerate() {
                    sums[v] += mse(&small(&render::render(&guess(a, b, t, k as f64, fields))), &truth);
                }
                n += 1;
            }
            t0 += 0.4;
        }
        let n = n as f64;
        print!("S{subject:02} tempo {:.2}: copy {:.5}", sub.tempo, copy / n);
        for (v, (name, _)) in variants.iter().enumerate() {
            print!(" | {name} {:.5}", sums[v] / n);
        }
        // How far the view pans in one frame, in pixels of the small frame.
        let step = (world::SIM_HZ / fps) as usize;
        let px = render::FOCAL * SIZE as f64 / render::HEIGHT as f64;
        let mut pans: Vec<f64> =
            states.windows(step + 1).step_by(step).map(|w| (w[step].yaw - w[0].yaw).abs() * px).collect();
        pans.sort_by(f64::total_cmp);
        let q = |p: f64| pans[((pans.len() - 1) as f64 * p) as usize];
        let mean = states.iter().map(|s| s.yaw).sum::<f64>() / states.len() as f64;
        let sd = (states.iter().map(|s| (s.yaw - mean).powi(2)).sum::<f64>() / states.len() as f64).sqrt();
        println!(
            " | pan px a frame p50 {:.3} p90 {:.3} p99 {:.3}, heading sd {:.2} px",
            q(0.5),
            q(0.9),
            q(0.99),
            sd * px
        );
    }
}
