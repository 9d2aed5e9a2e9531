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
