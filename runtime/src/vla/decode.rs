//! Decoding the answer: one LM pass per action token, logits restricted to the head of
//! each slot, specials forced (SPEC §2), every chosen id fed back through the conversion
//! module's table.

use super::{ARMS, Policy, StepReport, us};
use crate::error::{Result, RuntimeError};
use std::time::Instant;

impl Policy<'_> {
    /// Greedy decoding of every action token after the prefill, ids into the decode `ids`.
    pub(super) fn decode_actions(&mut self, rep: &mut StepReport) -> Result<()> {
        let tk = self.vla.tokens.clone();
        let (heads, codes, groups) = (self.heads, self.codes, self.groups);
        let hd = self.lm.cfg.hidden;
        let r = groups / ARMS;
        let mut pos = self.layout.prefill_len();
        let mut pass = 0;
        for g in 0..groups {
            for head in 0..heads {
                let t = Instant::now();
                let slot = g * heads + head;
                let first = tk.act_base as usize + head * codes;
                let d = self.h.decode.borrow(&mut self.arena)?;
                let row = &mut d.logits[slot * codes..(slot + 1) * codes];
                self.lm.logits(&mut self.compute, d.hidden, first, row)?;
                let code = argmax(row).ok_or(RuntimeError::NonFinite {
                    what: "action logits",
                    index: slot,
                })?;
                let id = head * codes + code;
                d.ids[slot] = id as u32;
                if g == groups - 1 && head == heads - 1 {
                    rep.times.decode_us[pass] = us(t);
                    pass += 1;
                    break;
                }
                // The chosen code's embedding; after a group's last head the forced
                // <eoa> of this arm and <soa> of the next group's arm run in the same pass.
                d.embeddings[..hd].copy_from_slice(&d.actions[id * hd..(id + 1) * hd]);
                let mut count = 1;
                if head == heads - 1 {
                    let eoa = if g / r == 0 {
                        tk.left_eoa
                    } else {
                        tk.right_eoa
                    };
                    let soa = if (g + 1) / r == 0 {
                        tk.left_soa
                    } else {
                        tk.right_soa
                    };
                    self.lm.embed_token(eoa, &mut d.embeddings[hd..2 * hd])?;
                    self.lm
                        .embed_token(soa, &mut d.embeddings[2 * hd..3 * hd])?;
                    count = 3;
                }
                self.visible[pos..pos + count].fill(true);
                self.lm_pass(pos, count)?;
                pos += count;
                rep.times.decode_us[pass] = us(t);
                pass += 1;
            }
        }
        rep.times.decode_passes = pass;
        rep.times.decode_total_us = rep.times.decode_us[..pass].iter().sum();
        Ok(())
    }

    /// Runs the LM on `count` positions from `start` (embeddings in `lm_x`), then the
    /// final norm of the last one into `hidden`.
    pub(super) fn lm_pass(&mut self, start: usize, count: usize) -> Result<()> {
        let mut b = self.h.lm.borrow(&mut self.arena)?;
        self.lm
            .forward(&mut self.compute, &mut b, &self.visible, start, count)
    }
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
