//! The decode loop of another answer length, for latency tables.

use super::decode::argmax;
use super::{MAX_PASSES, Observation, Policy, StepReport, us};
use crate::error::{Result, RuntimeError};
use m2tok_kernels::fpenv::FlushDenormals;
use std::time::Instant;

impl Policy<'_> {
    /// Runs the step's front (preprocess, vision, projector, prefill), then `tokens`
    /// plain greedy decode passes over `logit_rows` output rows each, feeding every chosen
    /// token back: the loop of a tokenizer with another answer length (binning, FAST, the
    /// RVQ baselines), for latency tables. The policy needs `extra_positions ≥ tokens`.
    pub fn bench_answer(
        &mut self,
        obs: &Observation<'_>,
        tokens: usize,
        logit_rows: usize,
    ) -> Result<StepReport> {
        let t_start = Instant::now();
        self.check(obs)?;
        let _flush = self.opts.flush_denormals.then(FlushDenormals::enable);
        let n = self.layout.prefill_len();
        if n + tokens > self.positions {
            return Err(RuntimeError::WrongSize {
                what: "benchmark answer tokens",
                got: tokens,
                expected: self.positions - n,
            });
        }
        let rows = logit_rows
            .min(self.lm.lm_head.rows())
            .min(self.heads * self.codes);
        let mut rep = StepReport::default();
        self.front(obs, &mut rep)?;
        let hd = self.lm.cfg.hidden;
        let first = self.vla.tokens.act_base as usize;
        let t_all = Instant::now();
        for i in 0..tokens {
            let t = Instant::now();
            let d = self.h.decode.borrow(&mut self.arena)?;
            let row = &mut d.logits[..rows];
            self.lm.logits(&mut self.compute, d.hidden, first, row)?;
            let code = argmax(row).ok_or(RuntimeError::NonFinite {
                what: "logits",
                index: i,
            })?;
            if i + 1 < tokens {
                self.lm
                    .embed_token((first + code) as u32, &mut d.embeddings[..hd])?;
                self.visible[n + i] = true;
                self.lm_pass(n + i, 1)?;
            }
            if i < MAX_PASSES {
                rep.times.decode_us[i] = us(t);
            }
        }
        rep.times.decode_passes = tokens.min(MAX_PASSES);
        rep.times.decode_total_us = us(t_all);
        rep.times.total_us = us(t_start);
        Ok(rep)
    }
}

impl Policy<'_> {
    /// The cost curve of verify passes: runs the step's front for `obs` once, then for
    /// each `k` of `ks` times `reps` LM passes over `k` positions right after the prompt
    /// (action-token embeddings), with every row on the decode arithmetic as a
    /// speculative verify pass runs (`rows_exact`) or on the many-row paths (prefill's).
    /// Writes the median microseconds per pass of each `k` into `out`. The policy needs
    /// `extra_positions ≥ max(ks)` if that exceeds the answer's positions.
    pub fn bench_pass(
        &mut self,
        obs: &Observation<'_>,
        ks: &[usize],
        reps: usize,
        rows_exact: bool,
        out: &mut [f64],
    ) -> Result<()> {
        self.check(obs)?;
        let _flush = self.opts.flush_denormals.then(FlushDenormals::enable);
        let n = self.layout.prefill_len();
        let mut rep = StepReport::default();
        self.front(obs, &mut rep)?;
        let hd = self.lm.cfg.hidden;
        let ids = self.heads * self.codes;
        let mut samples = Vec::with_capacity(reps.max(1));
        for (&k, o) in ks.iter().zip(out.iter_mut()) {
            if k == 0 || n + k > self.positions {
                return Err(RuntimeError::WrongSize {
                    what: "benchmark pass positions",
                    got: k,
                    expected: self.positions - n,
                });
            }
            samples.clear();
            for _ in 0..reps.max(1) {
                {
                    let d = self.h.decode.borrow(&mut self.arena)?;
                    for i in 0..k {
                        let id = (i * 7919) % ids;
                        d.embeddings[i * hd..(i + 1) * hd]
                            .copy_from_slice(&d.actions[id * hd..(id + 1) * hd]);
                    }
                }
                self.visible[n..n + k].fill(true);
                let t = Instant::now();
                self.compute.set_rows_exact(rows_exact);
                let ran = self.lm_pass(n, k);
                self.compute.set_rows_exact(false);
                ran?;
                samples.push(us(t));
            }
            samples.sort_by(f64::total_cmp);
            *o = samples[samples.len() / 2];
        }
        Ok(())
    }
}
