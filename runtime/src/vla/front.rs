//! The front of a step: preprocessing, the vision tower, the image projector, the prompt
//! and the prefill over the KV cache.

use super::{Observation, Policy, StepReport, prompt, us};
use crate::error::Result;
use std::time::Instant;

impl Policy<'_> {
    /// Preprocess, vision tower, image projector, prompt and prefill; leaves the
    /// final-norm hidden state of the prefill's last position in the decode `hidden`.
    pub(super) fn front(&mut self, obs: &Observation<'_>, rep: &mut StepReport) -> Result<()> {
        let h = self.h;
        let t = Instant::now();
        {
            let f = h.frame.borrow(&mut self.arena)?;
            self.pre.resize(obs.frame, f.resize_temp, f.resized)?;
            self.pre.patches(f.resized, f.patches)?;
        }
        rep.times.preprocess_us = us(t);

        let t = Instant::now();
        let mut vb = h.vision.borrow(&mut self.arena)?;
        self.vision.forward(&mut self.compute, &mut vb)?;
        rep.times.vision_us = us(t);

        let t = Instant::now();
        {
            let tokens = self.vision.cfg.tokens();
            let p = h.image.borrow(&mut self.arena)?;
            self.image_proj.forward(
                &mut self.compute,
                p.features,
                tokens,
                [p.a, p.b],
                p.embeddings,
            )?;
        }
        rep.times.projector_us = us(t);

        let t = Instant::now();
        let start = self.fill_prompt(obs, rep)?;
        let n = self.layout.prefill_len();
        // A prefill after a reused text prefix runs fewer rows: the kernels of the full
        // prefill keep it exact (`Compute::set_pass_rows`).
        self.compute.set_pass_rows(Some(n));
        let pass = self.lm_pass(start, n - start);
        self.compute.set_pass_rows(None);
        pass?;
        let [hidden, kept] = self
            .arena
            .get_many_mut([h.decode.hidden, h.prefill_hidden])?;
        kept.copy_from_slice(hidden);
        self.text_len_cached = Some(obs.text.len().min(self.layout.text_len));
        rep.times.prefill_us = us(t);
        Ok(())
    }

    /// Writes the prompt's ids and the input embeddings of the positions the prefill runs;
    /// returns the first of them (past the instruction's cached keys and values when the
    /// instruction is unchanged).
    fn fill_prompt(&mut self, obs: &Observation<'_>, rep: &mut StepReport) -> Result<usize> {
        let layout = self.layout;
        let n = layout.prefill_len();
        let hd = self.lm.cfg.hidden;
        let kept = obs.text.len().min(layout.text_len);
        let p = self.h.prompt.borrow(&mut self.arena)?;
        let reuse = self.opts.reuse_text_prefix
            && self.text_len_cached == Some(kept)
            && p.cached_text[..kept] == obs.text[..kept];
        self.text_len_cached = None;
        rep.text_truncated = prompt::fill(
            &layout,
            &self.vla,
            obs.text,
            obs.qpos,
            p.ids,
            &mut self.visible,
        );
        p.cached_text[..kept].copy_from_slice(&obs.text[..kept]);
        let start = if reuse { layout.text_prefix_len() } else { 0 };
        rep.reused_text_prefix = reuse;
        rep.prefill_positions = n - start;
        let image = layout.image_at..layout.image_at + layout.image_len;
        for pos in start..n {
            let row = &mut p.embeddings[(pos - start) * hd..(pos - start + 1) * hd];
            if image.contains(&pos) {
                let i = pos - layout.image_at;
                row.copy_from_slice(&p.image[i * hd..(i + 1) * hd]);
            } else {
                self.lm.embed_token(p.ids[pos], row)?;
            }
        }
        Ok(start)
    }
}
