//! The paper's per-modality features, built from a recording's raw streams.
//!
//! - Hand pose `[2, 24, 3]` (left, right): the hand skeleton chains over
//!   `xsens-segments/position_cm`, relative to each hand's carpus.
//! - Body pose `[28, 3]`: the body chains relative to `xsens-CoM/position_cm`.
//! - EMG `[2, 8]`: each Myo's channels, rectified and smoothed over [`EMG_ENVELOPE_S`] (the
//!   activation envelope: sampling raw 200 Hz EMG at the video clock would only alias noise).
//! - Hand force `[2, 32, 32]`: the two tactile gloves' pressure maps.
//! - Gaze `[2]`: the gaze position, clipped to [0, 1].
//! - Text `[1]`: the activity's index into the dataset's activity names (nearest, not linear).
//!
//! Normalization happens later, with training-split statistics ([`super::clips`]).

use shared_types::Modality;

use super::DataError;
use super::layout::{self, BODY_CHAIN, HAND_BASE, HAND_CHAIN, N_SEGMENTS};
use super::recording::{Recording, Segment, Stream};
use super::resample::Interp;

/// Window of the EMG envelope.
pub const EMG_ENVELOPE_S: f64 = 0.1;

/// One separately timed part of a modality's feature (the left and right gloves are two).
#[derive(Debug, Clone)]
pub struct Part {
    pub time: Vec<f64>,
    pub dim: usize,
    pub values: Vec<f64>,
    pub interp: Interp,
    /// Longest gap bridged between samples; `None` = the caller's default.
    pub max_gap: Option<f64>,
}

/// A modality's feature: its parts, concatenated in order, make one frame of
/// [`Modality::frame_dim`] values.
#[derive(Debug, Clone)]
pub struct Feature {
    pub modality: Modality,
    pub parts: Vec<Part>,
}

fn part(s: &Stream, values: Vec<f64>, dim: usize) -> Part {
    Part { time: s.time.clone(), dim, values, interp: Interp::Linear, max_gap: None }
}

/// Hand pose: 24 chain points per hand, minus the hand's carpus.
pub fn hand_pose(segments: &Stream) -> Part {
    let mut v = Vec::with_capacity(segments.time.len() * 144);
    for i in 0..segments.time.len() {
        let row = segments.row(i);
        for base in HAND_BASE {
            let carpus = &row[base * 3..base * 3 + 3];
            for &k in &HAND_CHAIN {
                let p = &row[(base + k) * 3..(base + k) * 3 + 3];
                v.extend((0..3).map(|d| p[d] - carpus[d]));
            }
        }
    }
    part(segments, v, 144)
}

/// Body pose: 28 chain points minus the centre of mass (interpolated onto the segments' times).
pub fn body_pose(segments: &Stream, com: &Stream) -> Part {
    let com_at =
        super::resample::resample(&com.time, &com.values, 3, &segments.time, Interp::Linear, f64::INFINITY);
    let mut v = Vec::with_capacity(segments.time.len() * 84);
    for (i, c) in com_at.iter().enumerate() {
        let row = segments.row(i);
        // Outside the CoM stream's span, the nearest CoM sample stands in.
        let c = c.clone().unwrap_or_else(|| {
            let j = if segments.time[i] < com.time[0] { 0 } else { com.time.len() - 1 };
            com.row(j).to_vec()
        });
        for &k in &BODY_CHAIN {
            v.extend((0..3).map(|d| row[k * 3 + d] - c[d]));
        }
    }
    part(segments, v, 84)
}

/// The EMG envelope: |x| averaged over a centred window of [`EMG_ENVELOPE_S`].
pub fn emg_envelope(emg: &Stream) -> Part {
    let n = emg.time.len();
    let rate = emg.rate_hz().max(1.0);
    let half = ((EMG_ENVELOPE_S * rate / 2.0).round() as usize).max(1);
    let mut v = vec![0.0; n * 8];
    for c in 0..8 {
        // Running sum of |x| for an O(n) centred average.
        let mut prefix = vec![0.0; n + 1];
        for i in 0..n {
            prefix[i + 1] = prefix[i] + emg.values[i * 8 + c].abs();
        }
        for i in 0..n {
            let (a, b) = (i.saturating_sub(half), (i + half + 1).min(n));
            v[i * 8 + c] = (prefix[b] - prefix[a]) / (b - a) as f64;
        }
    }
    part(emg, v, 8)
}

/// Reads every stream a modality needs and builds its feature; `None` when the recording does
/// not have the modality (e.g. no tactile gloves after S05).
pub fn build(
    rec: &Recording,
    m: Modality,
    segments: &[Segment],
    activity_names: &[String],
) -> Result<Option<Feature>, DataError> {
    let parts = match m {
        Modality::HandPose | Modality::BodyPose => {
            if !rec.has_stream(layout::SEGMENTS.0, layout::SEGMENTS.1) {
                return Ok(None);
            }
            let seg = rec.stream(layout::SEGMENTS.0, layout::SEGMENTS.1, Some(&[N_SEGMENTS, 3]))?;
            if m == Modality::HandPose {
                vec![hand_pose(&seg)]
            } else {
                let com = rec.stream(layout::COM.0, layout::COM.1, Some(&[3]))?;
                vec![body_pose(&seg, &com)]
            }
        }
        Modality::Emg => {
            if !layout::EMG.iter().all(|(d, s)| rec.has_stream(d, s)) {
                return Ok(None);
            }
            layout::EMG
                .iter()
                .map(|(d, s)| rec.stream(d, s, Some(&[8])).map(|st| emg_envelope(&st)))
                .collect::<Result<_, _>>()?
        }
        Modality::HandForce => {
            if !layout::TACTILE.iter().all(|(d, s)| rec.has_stream(d, s)) {
                return Ok(None);
            }
            layout::TACTILE
                .iter()
                .map(|(d, s)| rec.stream(d, s, Some(&[32, 32])).map(|st| part(&st, st.values.clone(), 1024)))
                .collect::<Result<_, _>>()?
        }
        Modality::Gaze => {
            if !rec.has_stream(layout::GAZE.0, layout::GAZE.1) {
                return Ok(None);
            }
            let g = rec.stream(layout::GAZE.0, layout::GAZE.1, Some(&[2]))?;
            let v = g.values.iter().map(|x| x.clamp(0.0, 1.0)).collect();
            vec![part(&g, v, 2)]
        }
        Modality::Text => {
            // A step function of the activity index, sampled at each segment's edges.
            let mut time = Vec::new();
            let mut values = Vec::new();
            for s in segments {
                let idx = activity_names.iter().position(|n| *n == s.activity).unwrap_or(0) as f64;
                time.extend([s.start, s.end]);
                values.extend([idx, idx]);
            }
            // Its samples are the segments' edges: any gap inside a segment is bridged.
            vec![Part { time, dim: 1, values, interp: Interp::Nearest, max_gap: Some(f64::INFINITY) }]
        }
    };
    debug_assert_eq!(parts.iter().map(|p| p.dim).sum::<usize>(), m.frame_dim());
    Ok(Some(Feature { modality: m, parts }))
}

/// The feature's frames at the times `at`; `None` where any part has no value.
pub fn at_times(f: &Feature, at: &[f64], max_gap: f64) -> Vec<Option<Vec<f32>>> {
    let per_part: Vec<_> = f
        .parts
        .iter()
        .map(|p| {
            super::resample::resample(&p.time, &p.values, p.dim, at, p.interp, p.max_gap.unwrap_or(max_gap))
        })
        .collect();
    (0..at.len())
        .map(|i| {
            let mut frame = Vec::with_capacity(f.modality.frame_dim());
            for p in &per_part {
                frame.extend(p[i].as_ref()?.iter().map(|&v| v as f32));
            }
            Some(frame)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(time: Vec<f64>, row_shape: Vec<usize>, values: Vec<f64>) -> Stream {
        Stream {
            path: "/test".into(),
            time,
            row_shape,
            values,
            dtype: "f64".into(),
            dropped_zero_rows: 0,
            repaired_duplicates: 0,
            repaired_nan_rows: 0,
        }
    }

    #[test]
    fn hand_pose_is_relative_to_the_carpus_and_follows_the_chains() {
        let mut row = vec![0.0; N_SEGMENTS * 3];
        for (k, v) in row.iter_mut().enumerate() {
            *v = k as f64;
        }
        let seg = stream(vec![0.0], vec![N_SEGMENTS, 3], row.clone());
        let p = hand_pose(&seg);
        assert_eq!(p.values.len(), 144);
        // First point of each hand is the carpus itself: zero.
        assert_eq!(&p.values[0..3], &[0.0, 0.0, 0.0]);
        // The left hand's 2nd chain point is the First Metacarpal (segment 24).
        let carpus = &row[23 * 3..23 * 3 + 3];
        assert_eq!(p.values[3], row[24 * 3] - carpus[0]);
        // The right hand starts at 72 with its own carpus (segment 43).
        assert_eq!(p.values[72 + 3 * 5 + 1], row[(43 + HAND_CHAIN[5]) * 3 + 1] - row[43 * 3 + 1]);
    }

    #[test]
    fn the_emg_envelope_rectifies_and_smooths() {
        let n = 400;
        let time: Vec<f64> = (0..n).map(|i| i as f64 / 200.0).collect();
        let values: Vec<f64> = (0..n * 8).map(|k| if (k / 8) % 2 == 0 { 50.0 } else { -50.0 }).collect();
        let p = emg_envelope(&stream(time, vec![8], values));
        assert!(p.values.iter().all(|&v| (v - 50.0).abs() < 1e-9), "|±50| averages to 50");
    }
}
