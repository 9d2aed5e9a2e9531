//! Executing chunks asynchronously: the chunk being played and the one that replaces it.
//!
//! Step `k` of a chunk is the target for control tick `capture_tick + k`, where
//! `capture_tick` is the tick at which its observation was taken. A chunk that arrives at
//! tick `t` is therefore `t − capture_tick` actions late (the delay counted in consumed
//! actions, not wall time); its steps before the current tick are in the past and skipped.
//! With [`Overlap::Switch`] the new chunk takes over at once; with [`Overlap::Blend`] the
//! first overlapping steps mix the old and new targets with fixed weights; with
//! [`Overlap::Ensemble`] every tick's target is the weighted mean of all kept chunks' steps
//! for that tick (ACT's temporal ensembling), so a policy asked as often as it can answer
//! moves smoothly instead of jumping at each new chunk.

use super::config::Overlap;
use m2tok_client::msg::{JOINTS, MAX_CHUNK_STEPS};

/// One control target: 14 joint values.
pub type Target = [f32; JOINTS];

/// Chunks [`Overlap::Ensemble`] keeps (the newest): SPEC's 8-step chunks arriving every
/// tick overlap 8 deep, and a prediction 16 chunks old has at most a tail left to add.
pub const ENSEMBLE_CHUNKS: usize = 16;

#[derive(Clone, Copy, Debug)]
struct Playing {
    /// The first `steps` rows are the chunk (a fixed array: the player allocates nothing).
    actions: [Target; MAX_CHUNK_STEPS],
    steps: usize,
    capture_tick: u64,
    obs_seq: u64,
}

impl Playing {
    fn at(&self, tick: u64) -> Option<&Target> {
        tick.checked_sub(self.capture_tick)
            .and_then(|k| self.actions[..self.steps].get(k as usize))
    }
}

/// What happened to an offered chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Offer {
    /// Taken; `delay` actions of it were already in the past.
    Taken {
        /// Consumed actions between its observation and its arrival.
        delay: u64,
    },
    /// Every step was already in the past: dropped (a deadline miss).
    TooLate {
        /// See `Taken::delay`.
        delay: u64,
    },
    /// Older than the chunk already playing: ignored.
    Older,
}

/// Plays chunks at the control rate; allocation-free.
#[derive(Clone, Debug)]
pub struct ChunkPlayer {
    overlap: Overlap,
    tick: u64,
    current: Option<Playing>,
    previous: Option<Playing>,
    switched_at: u64,
    /// [`Overlap::Ensemble`] only: the newest chunks, a ring of [`ENSEMBLE_CHUNKS`] sized at
    /// construction (empty otherwise) whose oldest entry is `kept_len` before `kept_next`.
    kept: Box<[Playing]>,
    kept_next: usize,
    kept_len: usize,
}

impl ChunkPlayer {
    /// A player with this overlap policy, at tick 0.
    pub fn new(overlap: Overlap) -> Self {
        let ring = if matches!(overlap, Overlap::Ensemble(_)) {
            ENSEMBLE_CHUNKS
        } else {
            0
        };
        let empty = Playing {
            actions: [[0.0; JOINTS]; MAX_CHUNK_STEPS],
            steps: 0,
            capture_tick: 0,
            obs_seq: 0,
        };
        ChunkPlayer {
            overlap,
            tick: 0,
            current: None,
            previous: None,
            switched_at: 0,
            // From a Vec: a boxed array literal would be built on the stack first (56 KB).
            kept: vec![empty; ring].into_boxed_slice(),
            kept_next: 0,
            kept_len: 0,
        }
    }

    /// The tick the next [`ChunkPlayer::advance`] call plays.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Sequence number of the observation behind the chunk playing.
    pub fn playing_seq(&self) -> Option<u64> {
        self.current.as_ref().map(|c| c.obs_seq)
    }

    /// Moves the next tick to `tick` if that lies ahead (time passed without ticks: their
    /// targets are skipped, never replayed); returns how many ticks were skipped.
    pub fn seek(&mut self, tick: u64) -> u64 {
        let skipped = tick.saturating_sub(self.tick);
        self.tick = self.tick.max(tick);
        skipped
    }

    /// Forgets the playing chunks (a stall voided their timing, or a new session began);
    /// the tick count is kept.
    pub fn clear(&mut self) {
        self.current = None;
        self.previous = None;
        self.kept_len = 0;
    }

    /// Offers a new chunk, one target per tick from `capture_tick`, the tick its
    /// observation was captured at; steps past [`MAX_CHUNK_STEPS`] are not kept.
    pub fn offer(&mut self, actions: &[Target], obs_seq: u64, capture_tick: u64) -> Offer {
        if self.current.as_ref().is_some_and(|c| obs_seq <= c.obs_seq) {
            return Offer::Older;
        }
        let steps = actions.len().min(MAX_CHUNK_STEPS);
        let delay = self.tick.saturating_sub(capture_tick);
        if delay >= steps as u64 {
            return Offer::TooLate { delay };
        }
        let mut next = Playing {
            actions: [[0.0; JOINTS]; MAX_CHUNK_STEPS],
            steps,
            capture_tick,
            obs_seq,
        };
        next.actions[..steps].copy_from_slice(&actions[..steps]);
        if !self.kept.is_empty() {
            self.kept[self.kept_next] = next;
            self.kept_next = (self.kept_next + 1) % self.kept.len();
            self.kept_len = (self.kept_len + 1).min(self.kept.len());
        }
        self.previous = self.current.replace(next);
        self.switched_at = self.tick;
        Offer::Taken { delay }
    }

    /// The target of this tick, then advances one tick; `None` once the playing chunk has
    /// run out (the caller holds).
    pub fn advance(&mut self) -> Option<Target> {
        self.play_at(self.tick)
    }

    /// The target of tick `t` (a control loop that ran twice in one period plays the same
    /// target twice); the next tick is then at least `t + 1`.
    pub fn play_at(&mut self, t: u64) -> Option<Target> {
        self.tick = self.tick.max(t + 1);
        // By reference: a Playing is 3.5 KB, and this runs every control tick.
        if let Overlap::Ensemble(m) = self.overlap {
            return self.ensemble_at(t, m);
        }
        let new = *self.current.as_ref()?.at(t)?;
        if let (Overlap::Blend(w), Some(prev)) = (&self.overlap, &self.previous) {
            let i = t.saturating_sub(self.switched_at) as usize;
            if let (Some(&wi), Some(old)) = (w.get(i), prev.at(t)) {
                let mut out = [0.0; JOINTS];
                for j in 0..JOINTS {
                    out[j] = wi * new[j] + (1.0 - wi) * old[j];
                }
                return Some(out);
            }
        }
        Some(new)
    }

    /// The weighted mean of the kept chunks' steps for tick `t`, oldest prediction first
    /// (weight `exp(−m·i)` for the `i`-th); `None` when none covers `t`.
    fn ensemble_at(&self, t: u64, m: f32) -> Option<Target> {
        let n = self.kept.len();
        let covering = || {
            (1..=self.kept_len)
                .rev()
                .filter_map(move |back| self.kept[(self.kept_next + n - back) % n].at(t))
        };
        let count = covering().count();
        if count == 0 {
            return None;
        }
        // Weights relative to the largest (the oldest for m ≥ 0, the newest for m < 0), so
        // none exceeds 1: exp(10 · 15) would overflow f32 and make the target NaN.
        let heaviest = if m < 0.0 { count - 1 } else { 0 };
        let mut out = [0.0f32; JOINTS];
        let mut total = 0.0f32;
        for (i, step) in covering().enumerate() {
            let w = (-m * (i as f32 - heaviest as f32)).exp();
            for (o, s) in out.iter_mut().zip(step) {
                *o += w * s;
            }
            total += w;
        }
        for o in &mut out {
            *o /= total;
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SPEC's chunk: 8 steps, step `k` all `base + k`.
    fn chunk(base: f32) -> Vec<Target> {
        chunk_of(8, base)
    }

    fn chunk_of(steps: usize, base: f32) -> Vec<Target> {
        (0..steps).map(|k| [base + k as f32; JOINTS]).collect()
    }

    #[test]
    fn a_chunk_plays_its_own_length() {
        let mut p = ChunkPlayer::new(Overlap::Switch);
        // 32 steps captured at 0, arriving at tick 20: taken (8 steps would be too late).
        p.tick = 20;
        assert_eq!(p.offer(&chunk(0.0), 1, 0), Offer::TooLate { delay: 20 });
        assert_eq!(
            p.offer(&chunk_of(32, 0.0), 2, 0),
            Offer::Taken { delay: 20 }
        );
        for k in 20..32 {
            assert_eq!(p.advance().unwrap()[0], k as f32);
        }
        assert_eq!(p.advance(), None, "holds after its 32nd step");
        // Longer than a message can carry: the steps past MAX_CHUNK_STEPS are not played.
        let t = p.tick();
        p.offer(&chunk_of(MAX_CHUNK_STEPS + 5, 0.0), 3, t);
        for _ in 0..MAX_CHUNK_STEPS {
            assert!(p.advance().is_some());
        }
        assert_eq!(p.advance(), None);
        assert_eq!(p.offer(&[], 4, p.tick()), Offer::TooLate { delay: 0 });
    }

    #[test]
    fn switch_skips_the_past_and_holds_when_out() {
        let mut p = ChunkPlayer::new(Overlap::Switch);
        assert_eq!(p.advance(), None);
        // Captured at tick 0, arrives at tick 3: 3 actions late.
        p.tick = 3;
        assert_eq!(p.offer(&chunk(100.0), 1, 0), Offer::Taken { delay: 3 });
        assert_eq!(p.advance().unwrap()[0], 103.0);
        assert_eq!(p.advance().unwrap()[0], 104.0);
        assert_eq!(p.offer(&chunk(0.0), 1, 0), Offer::Older);
        assert_eq!(p.offer(&chunk(200.0), 2, 5), Offer::Taken { delay: 0 });
        for k in 0..8 {
            assert_eq!(p.advance().unwrap()[0], 200.0 + k as f32);
        }
        assert_eq!(p.advance(), None);
        assert_eq!(p.offer(&chunk(300.0), 3, 1), Offer::TooLate { delay: 13 });
    }

    #[test]
    fn seek_skips_missed_ticks_and_clear_forgets() {
        let mut p = ChunkPlayer::new(Overlap::Switch);
        p.offer(&chunk(0.0), 1, 0);
        assert_eq!(p.advance().unwrap()[0], 0.0);
        // Five ticks' time passed: their targets are skipped, not played back to back.
        assert_eq!(p.seek(6), 5);
        assert_eq!(p.advance().unwrap()[0], 6.0);
        assert_eq!(p.seek(3), 0, "seeking back does nothing");
        assert_eq!(p.tick(), 7);
        // Twice in one period: the same target, and time does not run ahead.
        assert_eq!(p.play_at(7).unwrap()[0], 7.0);
        assert_eq!(p.play_at(7).unwrap()[0], 7.0);
        assert_eq!(p.tick(), 8);
        p.clear();
        assert_eq!((p.advance(), p.playing_seq()), (None, None));
        assert_eq!(p.offer(&chunk(0.0), 1, 9), Offer::Taken { delay: 0 });
    }

    #[test]
    fn ensemble_is_the_weighted_mean_of_every_chunk_covering_a_tick() {
        let m = 0.5f32;
        assert_eq!(ChunkPlayer::new(Overlap::Ensemble(m)).advance(), None);
        let mut p = ChunkPlayer::new(Overlap::Ensemble(m));
        // Chunks captured at ticks 0, 1, 2 (step k of the one at c is 10·c + k).
        for c in 0..3u64 {
            p.seek(c);
            let ch: Vec<Target> = (0..8).map(|k| [(10 * c + k) as f32; JOINTS]).collect();
            assert_eq!(p.offer(&ch, c + 1, c), Offer::Taken { delay: 0 });
        }
        // Tick 2: three predictions, oldest first 2, 11, 20, weights 1, e^-m, e^-2m.
        let w = [1.0, (-m).exp(), (-2.0 * m).exp()];
        let want = (2.0 * w[0] + 11.0 * w[1] + 20.0 * w[2]) / (w[0] + w[1] + w[2]);
        let got = p.advance().unwrap();
        assert!(
            got.iter().all(|v| (v - want).abs() < 1e-4),
            "{got:?} vs {want}"
        );
        // Ticks 8 and 9: the chunk from tick 0 has ended, then the one from tick 1.
        p.seek(8);
        let want = (17.0 * w[0] + 26.0 * w[1]) / (w[0] + w[1]);
        assert!((p.advance().unwrap()[3] - want).abs() < 1e-4);
        assert_eq!(
            p.advance().unwrap()[0],
            27.0,
            "tick 9: only the last chunk is left"
        );
        assert_eq!(p.advance(), None, "every chunk ran out: hold");
        p.clear();
        assert_eq!(p.playing_seq(), None);
        // Older than the newest is ignored; a cleared player starts from the next chunk alone.
        assert_eq!(p.tick(), 11);
        assert_eq!(p.offer(&chunk(0.0), 3, 11), Offer::Taken { delay: 0 });
        assert_eq!(p.offer(&chunk(5.0), 2, 11), Offer::Older);
        assert_eq!(p.advance().unwrap()[0], 0.0);
    }

    #[test]
    fn ensemble_keeps_only_the_newest_chunks_and_m_zero_is_the_plain_mean() {
        let mut p = ChunkPlayer::new(Overlap::Ensemble(0.0));
        // 20 long chunks all covering tick 20: only the newest ENSEMBLE_CHUNKS count.
        for c in 0..20u64 {
            let ch: Vec<Target> = (0..32).map(|_| [c as f32; JOINTS]).collect();
            p.offer(&ch, c + 1, 0);
        }
        p.seek(20);
        let kept = (20 - ENSEMBLE_CHUNKS)..20;
        let want = kept.clone().sum::<usize>() as f32 / kept.len() as f32;
        assert!((p.advance().unwrap()[13] - want).abs() < 1e-4);
        // The range's ends over a full ring: weights up to e^150 apart stay finite, and all
        // the weight goes to the newest (m = −10) or the oldest kept prediction (m = 10).
        for (m, want) in [(-10.0, 19.0), (10.0, (20 - ENSEMBLE_CHUNKS) as f32)] {
            let mut p = ChunkPlayer::new(Overlap::Ensemble(m));
            for c in 0..20u64 {
                p.offer(&[[c as f32; JOINTS]; 32], c + 1, 0);
            }
            p.seek(20);
            let got = p.advance().unwrap();
            assert!(
                got.iter().all(|v| (v - want).abs() < 1e-3),
                "m {m}: {got:?}"
            );
        }
    }

    #[test]
    fn blend_mixes_the_overlap_with_fixed_weights() {
        let mut p = ChunkPlayer::new(Overlap::Blend(vec![0.25, 0.75]));
        p.offer(&chunk(0.0), 1, 0);
        p.advance();
        p.advance(); // tick 2 next
        p.offer(&chunk(100.0), 2, 2);
        // tick 2: old step 2 = 2, new step 0 = 100 → 0.25·100 + 0.75·2
        assert!((p.advance().unwrap()[5] - (25.0 + 1.5)).abs() < 1e-5);
        assert!((p.advance().unwrap()[5] - (0.75 * 101.0 + 0.25 * 3.0)).abs() < 1e-4);
        assert_eq!(p.advance().unwrap()[5], 102.0);
    }
}
