//! Decoding the answer: one LM pass per action token, logits restricted to the head of
//! each slot, specials forced (SPEC §2), every chosen id fed back through the conversion
//! module's table.

use super::{ARMS, Policy, StepReport, us};
use crate::error::{Result, RuntimeError};
use m2tok_weights::SpecialTokens;
use std::time::Instant;

/// Slots decided per pass below which a step's drafts are judged not to pay.
const PAYING_SLOTS_PER_PASS: f64 = 1.5;
/// Steps decoded plainly after drafts stopped paying, before they are tried again.
const PLAIN_STEPS_AFTER_FALLBACK: u32 = 16;
/// Speculative steps between two plain ones that keep the plain decode time current (the
/// time the switch compares against).
const PLAIN_PROBE_EVERY: u32 = 32;
/// Shortest draft a verify pass takes after a mismatch: with one group end it is
/// 2 codes + 2 specials, one decode-sized product group (`compute::paths::DECODE_ROWS`).
const MIN_DRAFT: usize = 2;

/// What speculative decoding did in one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SpecCounts {
    /// Draft tokens fed to verify passes.
    pub drafted: usize,
    /// Of those, the ones equal to greedy's choice.
    pub accepted: usize,
    /// The step decoded plainly because drafts had stopped paying (or there was none).
    pub plain: bool,
}

/// Adaptive state across steps: how well drafts have paid, in passes and in time.
#[derive(Clone, Copy, Debug)]
pub(super) struct SpecState {
    /// Exponential average of slots decided per LM pass in speculative steps.
    slots_per_pass: f64,
    /// Exponential averages of decode time per slot, µs: plain and speculative steps
    /// (0: none measured yet). A verify pass over k rows costs more than one row —
    /// nearly k times on a compute-bound model — so fewer passes need not be faster.
    plain_us_per_slot: f64,
    spec_us_per_slot: f64,
    /// Plain steps left before drafts are tried again.
    plain_left: u32,
    /// Speculative steps since the last plain one.
    since_plain: u32,
}

impl Default for SpecState {
    fn default() -> Self {
        SpecState {
            slots_per_pass: 2.0 * PAYING_SLOTS_PER_PASS,
            plain_us_per_slot: 0.0,
            spec_us_per_slot: 0.0,
            plain_left: 0,
            since_plain: 0,
        }
    }
}

impl SpecState {
    /// Whether this step should verify drafts, counting down a fallback; every
    /// [`PLAIN_PROBE_EVERY`]-th step is plain so that the plain time stays measured.
    pub(super) fn try_drafts(&mut self) -> bool {
        if self.plain_left > 0 {
            self.plain_left -= 1;
            return false;
        }
        if self.since_plain >= PLAIN_PROBE_EVERY {
            return false;
        }
        true
    }

    /// Records a plain step that decoded `slots` in `decode_us` µs.
    pub(super) fn record_plain(&mut self, slots: usize, decode_us: f64) {
        self.since_plain = 0;
        self.plain_us_per_slot = ema(self.plain_us_per_slot, decode_us / slots.max(1) as f64);
    }

    /// Records a speculative step that decided `slots` in `passes` LM passes and
    /// `decode_us` µs. Drafts are switched off for a while when they decide too few
    /// slots per pass, or when they take longer per slot than plain decoding.
    pub(super) fn record(&mut self, slots: usize, passes: usize, decode_us: f64) {
        self.since_plain += 1;
        let rate = slots as f64 / passes.max(1) as f64;
        self.slots_per_pass = ema(self.slots_per_pass, rate);
        self.spec_us_per_slot = ema(self.spec_us_per_slot, decode_us / slots.max(1) as f64);
        let slower = self.plain_us_per_slot > 0.0 && self.spec_us_per_slot > self.plain_us_per_slot;
        if self.slots_per_pass < PAYING_SLOTS_PER_PASS || slower {
            self.plain_left = PLAIN_STEPS_AFTER_FALLBACK;
            self.slots_per_pass = 2.0 * PAYING_SLOTS_PER_PASS;
            // Drafts get a fresh chance after the fallback: judged on new times.
            self.spec_us_per_slot = 0.0;
        }
    }
}

impl Policy<'_> {
    /// Greedy decoding of every action token after the prefill, ids into the decode
    /// `ids`. With `max_draft > 1`, the draft in the decode `draft` buffer is verified
    /// up to `max_draft` slots per LM pass (speculative decoding): one pass runs the
    /// decided token and the next drafted ones (forced specials at their places), the
    /// drafts equal to greedy's choice are accepted with the model's own token at the
    /// first mismatch, and the cache positions after it are simply rewritten by the next
    /// pass (no query attends past itself). The ids, logits and chunk are bit-identical
    /// to plain decoding (`max_draft` 1): verify passes run with
    /// [`Compute::set_rows_exact`], so each row gets a one-token pass's arithmetic.
    ///
    /// With `refine` (Jacobi iteration) the window stays at `max_draft` slots and the
    /// slots behind a pass's first mismatch are re-drafted with that pass's choices
    /// there (computed on a partly wrong prefix: a guess, verified like any draft).
    pub(super) fn decode_answer(
        &mut self,
        rep: &mut StepReport,
        max_draft: usize,
        refine: bool,
    ) -> Result<SpecCounts> {
        let tk = self.vla.tokens.clone();
        let (heads, codes, groups) = (self.heads, self.codes, self.groups);
        let slots = groups * heads;
        let hd = self.lm.cfg.hidden;
        let p0 = self.layout.prefill_len();
        // Slot s's token sits here; the state that chooses it, one position before.
        let tok_pos = |s: usize| p0 + (s / heads) * (heads + 2) + s % heads;
        let arm_tokens = |g: usize| group_specials(&tk, groups, g);
        let mut counts = SpecCounts {
            plain: max_draft <= 1,
            ..SpecCounts::default()
        };
        let mut len = max_draft.max(1);
        let mut pass = 0;
        let mut t = Instant::now();
        self.choose(0)?;
        let mut s = 0;
        while s + 1 < slots {
            let l = len.min(slots - 1 - s);
            // Feed slots s .. s + fed: s decided, the rest drafted (a draft id outside its
            // slot's head ends the draft), each group's last code followed by <eoa><soa>.
            let (mut rows, mut fed) = (0, 0);
            {
                let d = self.h.decode.borrow(&mut self.arena)?;
                for j in s..s + l {
                    let head = j % heads;
                    let id = if j == s { d.ids[s] } else { d.draft[j] } as usize;
                    if j > s && !(head * codes..(head + 1) * codes).contains(&id) {
                        break;
                    }
                    let need = (rows + 3) * hd;
                    if need > d.embeddings.len() {
                        return Err(RuntimeError::WrongSize {
                            what: "verify pass embeddings",
                            got: d.embeddings.len(),
                            expected: need,
                        });
                    }
                    d.embeddings[rows * hd..(rows + 1) * hd]
                        .copy_from_slice(&d.actions[id * hd..(id + 1) * hd]);
                    rows += 1;
                    if head == heads - 1 {
                        let g = j / heads;
                        self.lm.embed_token(
                            arm_tokens(g).1,
                            &mut d.embeddings[rows * hd..(rows + 1) * hd],
                        )?;
                        self.lm.embed_token(
                            arm_tokens(g + 1).0,
                            &mut d.embeddings[(rows + 1) * hd..(rows + 2) * hd],
                        )?;
                        rows += 2;
                    }
                    fed += 1;
                }
            }
            let start = tok_pos(s);
            self.visible[start..start + rows].fill(true);
            self.compute.set_rows_exact(fed > 1);
            let ran = self.lm_pass(start, rows);
            self.compute.set_rows_exact(false);
            ran?;
            // The pass gives the states of slots s + 1 ..= s + fed; check the drafts fed.
            let mut next = s + fed;
            for j in s + 1..=s + fed {
                // The pass left its last row's norm in `hidden`; with one slot fed (plain
                // decoding) that is the only state, so only verify passes norm each row.
                self.choose_from_row(j, (fed > 1).then(|| tok_pos(j) - 1 - start))?;
                if j < s + fed {
                    counts.drafted += 1;
                    let d = self.h.decode.borrow(&mut self.arena)?;
                    if d.ids[j] != d.draft[j] {
                        next = j;
                        break;
                    }
                    counts.accepted += 1;
                }
            }
            if refine && next < s + fed {
                for j in next + 1..=s + fed {
                    // The guess lands in `ids`, overwritten when slot j is decided.
                    self.choose_from_row(j, Some(tok_pos(j) - 1 - start))?;
                    let d = self.h.decode.borrow(&mut self.arena)?;
                    d.draft[j] = d.ids[j];
                }
            }
            // Longer drafts while they are all accepted, back to the shortest on a miss.
            len = if refine {
                max_draft.max(1)
            } else if next == s + l && fed == l {
                (2 * len).min(max_draft.max(1))
            } else {
                MIN_DRAFT.min(max_draft.max(1))
            };
            s = next;
            rep.times.decode_us[pass] = us(t);
            pass += 1;
            t = Instant::now();
        }
        rep.times.decode_passes = pass;
        rep.times.decode_total_us = rep.times.decode_us[..pass].iter().sum();
        Ok(counts)
    }

    /// Parallel decoding (`m2tok.vla.decode = parallel`): one LM pass over the answer
    /// after the prefill's first `<soa>`, [`parallel_block_len`] positions: per group
    /// `heads` zero rows (the action slots), its `<eoa>`, then the next group's `<soa>`.
    /// The block's positions attend to each other both ways and to the visible prompt
    /// ([`super::qwen2::Qwen2::forward`], not causal); each slot's own output row, final-normed,
    /// chooses its code among its head's logits. Nothing chosen is fed back, so the ids
    /// do not depend on each other's rounding, and there are no drafts to verify.
    pub(super) fn decode_parallel(&mut self, rep: &mut StepReport) -> Result<SpecCounts> {
        let tk = self.vla.tokens.clone();
        let (heads, groups) = (self.heads, self.groups);
        let hd = self.lm.cfg.hidden;
        let arm_tokens = |g: usize| group_specials(&tk, groups, g);
        let start = self.layout.prefill_len();
        let rows = parallel_block_len(groups, heads);
        let t = Instant::now();
        {
            let d = self.h.decode.borrow(&mut self.arena)?;
            let have = d.embeddings.len();
            let e = d
                .embeddings
                .get_mut(..rows * hd)
                .ok_or(RuntimeError::WrongSize {
                    what: "parallel answer embeddings",
                    got: have,
                    expected: rows * hd,
                })?;
            e.fill(0.0);
            for g in 0..groups {
                let eoa = g * (heads + 2) + heads;
                self.lm
                    .embed_token(arm_tokens(g).1, &mut e[eoa * hd..(eoa + 1) * hd])?;
                if g + 1 < groups {
                    self.lm
                        .embed_token(arm_tokens(g + 1).0, &mut e[(eoa + 1) * hd..(eoa + 2) * hd])?;
                }
            }
        }
        self.visible[start..start + rows].fill(true);
        {
            let mut b = self.h.lm.borrow(&mut self.arena)?;
            self.lm
                .forward(&mut self.compute, &mut b, &self.visible, start, rows, false)?;
        }
        for s in 0..groups * heads {
            self.choose_from_row(s, Some((s / heads) * (heads + 2) + s % heads))?;
        }
        rep.times.decode_us[0] = us(t);
        rep.times.decode_passes = 1;
        rep.times.decode_total_us = rep.times.decode_us[0];
        Ok(SpecCounts {
            plain: true,
            ..SpecCounts::default()
        })
    }

    /// Chooses slot `s`'s code from row `row` of the last pass, final-normed into the
    /// decode `hidden` first; `None`: the pass's last row, whose norm is already there.
    fn choose_from_row(&mut self, s: usize, row: Option<usize>) -> Result<()> {
        if let Some(row) = row {
            let mut b = self.h.lm.borrow(&mut self.arena)?;
            self.lm.final_norm_row(&self.compute, &mut b, row)?;
        }
        self.choose(s)
    }

    /// Chooses slot `s`'s code from the final-norm state in the decode `hidden`: the
    /// logits of its head's rows only, their first largest value.
    fn choose(&mut self, s: usize) -> Result<()> {
        let codes = self.codes;
        let head = s % self.heads;
        let first = self.vla.tokens.act_base as usize + head * codes;
        let d = self.h.decode.borrow(&mut self.arena)?;
        let row = &mut d.logits[s * codes..(s + 1) * codes];
        self.lm.logits(&mut self.compute, d.hidden, first, row)?;
        let code = argmax(row).ok_or(RuntimeError::NonFinite {
            what: "action logits",
            index: s,
        })?;
        d.ids[s] = (head * codes + code) as u32;
        Ok(())
    }

    /// Runs the LM on `count` positions from `start` (embeddings in `lm_x`), then the
    /// final norm of the last one into `hidden`.
    pub(super) fn lm_pass(&mut self, start: usize, count: usize) -> Result<()> {
        let mut b = self.h.lm.borrow(&mut self.arena)?;
        self.lm
            .forward(&mut self.compute, &mut b, &self.visible, start, count, true)
    }
}

/// `<soa>` and `<eoa>` of answer group `g` of `groups` (the left arm's half first).
fn group_specials(t: &SpecialTokens, groups: usize, g: usize) -> (u32, u32) {
    if g < groups / ARMS {
        (t.left_soa, t.left_eoa)
    } else {
        (t.right_soa, t.right_eoa)
    }
}

/// Positions of a parallel-decoding answer block after the prefill's first `<soa>`:
/// `groups` groups of `heads` codes and their `<eoa>`, a `<soa>` between two groups.
pub(super) fn parallel_block_len(groups: usize, heads: usize) -> usize {
    groups * (heads + 2) - 1
}

/// Exponential average with weight ½ on the new value; the first value as it is.
fn ema(avg: f64, x: f64) -> f64 {
    if avg > 0.0 { 0.5 * avg + 0.5 * x } else { x }
}

/// Index of the first largest value; `None` if any value is NaN.
pub(super) fn argmax(x: &[f32]) -> Option<usize> {
    let mut best = 0;
    for (i, &v) in x.iter().enumerate() {
        if v.is_nan() {
            return None;
        }
        if v > x[best] {
            best = i;
        }
    }
    Some(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Drafts that stop paying switch speculative steps off for a while, then they are
    /// tried again; paying drafts never switch them off.
    #[test]
    fn the_fallback_switches_drafts_off_and_back_on() {
        let mut s = SpecState::default();
        s.record_plain(64, 6400.0); // 100 µs per slot plainly
        for i in 0..100 {
            if !s.try_drafts() {
                // The periodic plain step, not a fallback.
                assert_eq!(
                    i % (PLAIN_PROBE_EVERY as usize + 1),
                    PLAIN_PROBE_EVERY as usize
                );
                s.record_plain(64, 6400.0);
                continue;
            }
            s.record(64, 8, 3200.0); // 8 slots per pass, half plain's time: pays
        }
        // About one slot per pass does not pay: off within a few such steps.
        let mut recorded = 0;
        while s.try_drafts() {
            s.record(64, 63, 3200.0);
            recorded += 1;
            assert!(
                recorded <= 5,
                "drafts still on after {recorded} steps that did not pay"
            );
        }
        // That call was the first plain step; the rest follow, then drafts again.
        let off = 1
            + (0..PLAIN_STEPS_AFTER_FALLBACK)
                .take_while(|_| !s.try_drafts())
                .count();
        assert_eq!(off as u32, PLAIN_STEPS_AFTER_FALLBACK);
    }

    /// Drafts that decide many slots per pass but take longer than plain decoding (a
    /// compute-bound model) are switched off too: the worst case is bounded in time.
    #[test]
    fn drafts_slower_than_plain_decoding_are_switched_off() {
        let mut s = SpecState::default();
        s.record_plain(64, 6400.0);
        assert!(s.try_drafts());
        s.record(64, 8, 9600.0); // 8 slots per pass, 1.5× plain's time per slot
        assert!(!s.try_drafts(), "drafts 1.5× slower than plain still on");
        // Before any plain step is measured, time cannot judge: drafts stay on.
        let mut fresh = SpecState::default();
        fresh.record(64, 8, 9600.0);
        assert!(fresh.try_drafts());
    }

    #[test]
    fn argmax_takes_the_first_largest_and_refuses_nan() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, -1.0]), Some(1));
        assert_eq!(argmax(&[1.0, f32::NAN]), None);
    }
}
