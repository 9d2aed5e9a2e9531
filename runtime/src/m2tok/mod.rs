//! The M²Tok action tokenizer on the kernels (SPEC §1): encoder, multi-head
//! multi-codebook quantizer and decoder, read from a converted model file.
//!
//! One arm's chunk is `chunk_len × action_dim` in-chunk deltas (`x[t] = a[t] − a[0]`);
//! it becomes `latent_steps × quant_heads` token ids, id = `head · codes + code` (the
//! released quantizer's convention), ordered latent step first. A bimanual 14-dim chunk
//! is the two arms side by side.

mod layers;

use crate::arena::{Arena, ArenaLayout, Buf};
use crate::error::{Result, RuntimeError, check_finite};
use layers::{Conv, ProcessBuffers, ProcessLayer, ResBlock};
use m2tok_kernels::codebook::{self, CodebookShape};
use m2tok_kernels::{Isa, activation, conv};
use m2tok_weights::{M2TokConfig, ModelConfig, ModelFile};

/// Latent vectors from which the codebook search runs as a matrix product.
const GEMM_SEARCH_MIN: usize = 16;

/// Arms of a bimanual chunk.
pub const ARMS: usize = 2;

/// The tokenizer's weights, borrowed from the model file, and its normalised codebooks.
pub struct M2Tok<'a> {
    cfg: M2TokConfig,
    isa: Isa,
    enc_in: Conv<'a>,
    down: Vec<(Conv<'a>, Vec<ResBlock<'a>>)>,
    enc_out: Conv<'a>,
    quant: Vec<ProcessLayer<'a>>,
    /// `[heads, codes, code_dim]`, rows L2-normalised at load.
    codebooks: Vec<f32>,
    post: Vec<ProcessLayer<'a>>,
    up: Vec<(Vec<ResBlock<'a>>, Conv<'a>)>,
    dec_out: Conv<'a>,
    sizes: Sizes,
}

/// Largest buffer each stage needs, found by walking the layers once at load.
#[derive(Clone, Copy, Debug, Default)]
struct Sizes {
    act: usize,
    res_hidden: usize,
    conv_scratch: usize,
    wide: usize,
}

/// Working buffers for encoding or decoding up to `capacity` arm-chunks at a time (one
/// workspace per thread). The convolution stages run one chunk at a time in the `x`/`y`
/// buffers; the wide ProcessLayers, which hold most weights, run on all chunks at once in
/// the batch buffers, so their weights are read once per batch.
pub struct Workspace {
    arena: Arena,
    capacity: usize,
    x: Buf<f32>,
    y: Buf<f32>,
    ra: Buf<f32>,
    rh: Buf<f32>,
    scratch: Buf<f32>,
    bx: Buf<f32>,
    by: Buf<f32>,
    norm: Buf<f32>,
    q: Buf<f32>,
    k: Buf<f32>,
    v: Buf<f32>,
    a: Buf<f32>,
    g: Buf<f32>,
    u: Buf<f32>,
    code_scratch: Buf<f32>,
    /// Per-arm deltas of bimanual batches (outside the arena: lent to the batch calls).
    stage: Vec<f32>,
}

impl<'a> M2Tok<'a> {
    /// Loads the tokenizer from a model file (either kind carries one), checking every
    /// tensor's shape against the file's config.
    pub fn load(file: &'a ModelFile, isa: Isa) -> Result<Self> {
        let cfg = ModelConfig::read(file.header())?.m2tok;
        let (c, hid, e) = (cfg.hidden, cfg.resnet_width, cfg.rms_eps);
        let res = |prefix: String| -> Result<Vec<ResBlock<'a>>> {
            (0..cfg.resnet_blocks)
                .map(|b| ResBlock::load(file, &format!("{prefix}.model.{b}"), c, hid))
                .collect()
        };
        let enc_in = Conv::load(file, "encoder.model.0.0", cfg.action_dim, c, 3, 1, 1)?;
        let mut down = Vec::new();
        for d in 1..=cfg.down_blocks {
            down.push((
                Conv::load(file, &format!("encoder.model.{d}.0"), c, c, 4, 2, 1)?,
                res(format!("encoder.model.{d}.1"))?,
            ));
        }
        let enc_out = Conv::load(
            file,
            &format!("encoder.model.{}", cfg.down_blocks + 1),
            c,
            c,
            3,
            1,
            1,
        )?;
        let layers = |prefix: &str, dims: &[usize]| -> Result<Vec<ProcessLayer<'a>>> {
            dims.windows(2)
                .enumerate()
                .map(|(i, w)| {
                    ProcessLayer::load(
                        file,
                        &format!("{prefix}.{i}"),
                        w[0],
                        w[1],
                        cfg.attn_heads,
                        e,
                    )
                })
                .collect()
        };
        let quant = layers("quant_proj", &cfg.quant_dims)?;
        let post = layers("post_quant_proj", &cfg.post_quant_dims)?;
        let mut codebooks = Vec::with_capacity(cfg.quant_heads * cfg.codes * cfg.code_dim);
        for h in 0..cfg.quant_heads {
            let t = file.tensor(&format!("quantizer.codebooks.{h}.codebook.weight"))?;
            t.expect_shape(&[cfg.codes, cfg.code_dim])?;
            codebooks.extend_from_slice(t.as_f32()?);
        }
        check_finite("codebooks", &codebooks)?;
        codebook::l2_normalize_rows(isa, &mut codebooks, cfg.code_dim)?;
        let mut up = Vec::new();
        for u in 0..cfg.down_blocks {
            up.push((
                res(format!("decoder.model.{u}.0"))?,
                Conv::load(file, &format!("decoder.model.{u}.2"), c, c, 3, 1, 1)?,
            ));
        }
        let dec_out = Conv::load(
            file,
            &format!("decoder.model.{}", cfg.down_blocks),
            c,
            cfg.action_dim,
            3,
            1,
            1,
        )?;
        let mut m = M2Tok {
            cfg,
            isa,
            enc_in,
            down,
            enc_out,
            quant,
            codebooks,
            post,
            up,
            dec_out,
            sizes: Sizes::default(),
        };
        m.sizes = m.measure()?;
        Ok(m)
    }

    /// Walks the stages with their real time lengths to size the workspace.
    fn measure(&self) -> Result<Sizes> {
        let c = &self.cfg;
        let mut s = Sizes {
            res_hidden: c.chunk_len * c.resnet_width,
            ..Sizes::default()
        };
        let mut conv_need = |cv: &Conv<'_>, t_in: usize| -> usize {
            s.conv_scratch = s.conv_scratch.max(cv.shape(t_in).scratch_len());
            cv.t_out(t_in)
        };
        let mut t = conv_need(&self.enc_in, c.chunk_len);
        for (d, _) in &self.down {
            t = conv_need(d, t);
        }
        t = conv_need(&self.enc_out, t);
        if t != c.latent_steps() {
            return Err(RuntimeError::WrongModel(format!(
                "encoder yields {t} latent steps, config says {}",
                c.latent_steps()
            )));
        }
        for (_, cv) in &self.up {
            t = conv_need(cv, 2 * t);
        }
        t = conv_need(&self.dec_out, t);
        if t != c.chunk_len {
            return Err(RuntimeError::WrongModel(format!(
                "decoder yields {t} steps, chunk_len is {}",
                c.chunk_len
            )));
        }
        // Residual convs keep the length; the widest is the k=3 conv at full length.
        let res_scratch = c.chunk_len * c.hidden.max(c.resnet_width) * 3;
        s.conv_scratch = s.conv_scratch.max(res_scratch);
        let widest = c
            .quant_dims
            .iter()
            .chain(&c.post_quant_dims)
            .copied()
            .max()
            .unwrap_or(0);
        s.wide = c.latent_steps() * widest;
        s.act = (c.chunk_len * c.hidden.max(c.action_dim)).max(s.wide);
        Ok(s)
    }

    /// The L2-normalised codebooks, `[heads, codes, code_dim]` (the vectors the VLA's
    /// conversion module maps to action-token embeddings).
    pub fn normalized_codebooks(&self) -> &[f32] {
        &self.codebooks
    }

    /// The config read from the file.
    pub fn config(&self) -> &M2TokConfig {
        &self.cfg
    }

    /// Tokens per arm and chunk (`latent_steps × quant_heads`).
    pub fn tokens_per_arm(&self) -> usize {
        self.cfg.tokens_per_arm()
    }

    /// A workspace for one bimanual chunk (two arm-chunks) at a time, allocated once;
    /// reuse it for every call.
    pub fn workspace(&self) -> Result<Workspace> {
        self.batch_workspace(ARMS)
    }

    /// A workspace for batches of up to `capacity` arm-chunks.
    pub fn batch_workspace(&self, capacity: usize) -> Result<Workspace> {
        let (s, c) = (self.sizes, &self.cfg);
        let cap = capacity.max(1);
        let latents = cap * c.latent_steps();
        let mut l = ArenaLayout::new();
        let x = l.add::<f32>("x", cap * s.act);
        let y = l.add::<f32>("y", cap * s.act);
        let ra = l.add::<f32>("res_a", cap * c.chunk_len * c.hidden);
        let rh = l.add::<f32>("res_hidden", cap * s.res_hidden);
        let scratch = l.add::<f32>("conv_scratch", cap * s.conv_scratch);
        let wide = cap * s.wide;
        let mut b = || l.add::<f32>("batch", wide);
        let (bx, by, norm, q, k, v, a, g, u) = (b(), b(), b(), b(), b(), b(), b(), b(), b());
        let search = codebook::gemm_scratch_len(&CodebookShape {
            batch: latents,
            heads: c.quant_heads,
            codes: c.codes,
            dim: c.code_dim,
        });
        let code_scratch = l.add::<f32>("code_scratch", search);
        let stage = vec![0.0; cap * c.chunk_len * c.action_dim];
        Ok(Workspace {
            arena: Arena::new(l)?,
            capacity: cap,
            x,
            y,
            ra,
            rh,
            scratch,
            bx,
            by,
            norm,
            q,
            k,
            v,
            a,
            g,
            u,
            code_scratch,
            stage,
        })
    }

    fn process(&self, ws: &mut Workspace, layers: &[ProcessLayer<'_>], items: usize) -> Result<()> {
        let r = self.cfg.latent_steps();
        for p in layers {
            let [x, y, norm, q, k, v, a, g, u] = ws
                .arena
                .get_many_mut([ws.bx, ws.by, ws.norm, ws.q, ws.k, ws.v, ws.a, ws.g, ws.u])?;
            p.forward(
                self.isa,
                items,
                r,
                x,
                y,
                ProcessBuffers {
                    norm,
                    q,
                    k,
                    v,
                    a,
                    g,
                    u,
                },
            )?;
            std::mem::swap(&mut ws.bx, &mut ws.by);
        }
        Ok(())
    }

    fn res_blocks(
        &self,
        ws: &mut Workspace,
        blocks: &[ResBlock<'_>],
        items: usize,
        t: usize,
    ) -> Result<()> {
        for b in blocks {
            let [x, ra, rh, scratch] = ws.arena.get_many_mut([ws.x, ws.ra, ws.rh, ws.scratch])?;
            b.forward(self.isa, items, t, x, ra, rh, scratch)?;
        }
        Ok(())
    }

    fn conv(&self, ws: &mut Workspace, cv: &Conv<'_>, items: usize, t_in: usize) -> Result<usize> {
        let [x, y, scratch] = ws.arena.get_many_mut([ws.x, ws.y, ws.scratch])?;
        cv.forward(self.isa, items, t_in, x, y, scratch)?;
        std::mem::swap(&mut ws.x, &mut ws.y);
        Ok(cv.t_out(t_in))
    }

    /// Token ids of one arm's chunk of deltas (`chunk_len × action_dim`, row-major) into
    /// `ids` (`tokens_per_arm` long).
    pub fn encode_arm(&self, ws: &mut Workspace, deltas: &[f32], ids: &mut [u32]) -> Result<()> {
        self.encode_batch(ws, deltas, ids)
    }

    /// One arm's chunk of deltas (`chunk_len × action_dim`) from its token ids.
    pub fn decode_arm(&self, ws: &mut Workspace, ids: &[u32], deltas: &mut [f32]) -> Result<()> {
        self.decode_batch(ws, ids, deltas)
    }

    /// Token ids of `items` arm-chunks of deltas at once (`deltas`: `items × chunk_len ×
    /// action_dim`; `ids`: `items × tokens_per_arm`); `items` at most the workspace's
    /// capacity.
    pub fn encode_batch(&self, ws: &mut Workspace, deltas: &[f32], ids: &mut [u32]) -> Result<()> {
        let c = &self.cfg;
        let per_in = c.chunk_len * c.action_dim;
        let items = self.batch_items(ws, deltas.len(), per_in, "action chunks")?;
        if ids.len() != items * self.tokens_per_arm() {
            return Err(RuntimeError::WrongSize {
                what: "token ids",
                got: ids.len(),
                expected: items * self.tokens_per_arm(),
            });
        }
        check_finite("action chunk", deltas)?;
        // Convolution stages on all chunks at once, then the latents move to the batch buffer.
        ws.arena.get_mut(ws.x)?[..items * per_in].copy_from_slice(deltas);
        let mut t = self.conv(ws, &self.enc_in, items, c.chunk_len)?;
        activation::relu(
            self.isa,
            &mut ws.arena.get_mut(ws.x)?[..items * t * c.hidden],
        );
        for (d, blocks) in &self.down {
            t = self.conv(ws, d, items, t)?;
            self.res_blocks(ws, blocks, items, t)?;
        }
        self.conv(ws, &self.enc_out, items, t)?;
        {
            let zlen = items * c.latent_steps() * c.hidden;
            let [x, bx] = ws.arena.get_many_mut([ws.x, ws.bx])?;
            bx[..zlen].copy_from_slice(&x[..zlen]);
        }
        self.process(ws, &self.quant, items)?;
        let latents = items * c.latent_steps();
        let shape = CodebookShape {
            batch: latents,
            heads: c.quant_heads,
            codes: c.codes,
            dim: c.code_dim,
        };
        let [z, scratch] = ws.arena.get_many_mut([ws.bx, ws.code_scratch])?;
        let z = &z[..latents * c.quant_heads * c.code_dim];
        if latents >= GEMM_SEARCH_MIN {
            codebook::nearest_codes_gemm(self.isa, &shape, z, &self.codebooks, ids, scratch)?;
        } else {
            codebook::nearest_codes(self.isa, &shape, z, &self.codebooks, ids)?;
        }
        // The released quantizer offsets each head's ids by head · codes.
        for (i, id) in ids.iter_mut().enumerate() {
            *id += ((i % c.quant_heads) * c.codes) as u32;
        }
        Ok(())
    }

    /// Deltas of `items` arm-chunks (`items × chunk_len × action_dim`) from their ids
    /// (`items × tokens_per_arm`).
    pub fn decode_batch(&self, ws: &mut Workspace, ids: &[u32], deltas: &mut [f32]) -> Result<()> {
        let c = &self.cfg;
        let per_ids = self.tokens_per_arm();
        let items = self.batch_items(ws, ids.len(), per_ids, "token ids")?;
        let n_out = c.chunk_len * c.action_dim;
        if deltas.len() != items * n_out {
            return Err(RuntimeError::WrongSize {
                what: "action chunks",
                got: deltas.len(),
                expected: items * n_out,
            });
        }
        let (h, n, d) = (c.quant_heads, c.codes, c.code_dim);
        for (i, &id) in ids.iter().enumerate() {
            let head = i % h;
            let (lo, hi) = ((head * n) as u32, ((head + 1) * n) as u32);
            if id < lo || id >= hi {
                return Err(RuntimeError::BadToken {
                    index: i,
                    id,
                    head,
                    lo,
                    hi,
                });
            }
        }
        {
            let bx = ws.arena.get_mut(ws.bx)?;
            for (i, &id) in ids.iter().enumerate() {
                // Rows of head `h` start at h · codes, so the offset id indexes them directly.
                bx[i * d..(i + 1) * d]
                    .copy_from_slice(&self.codebooks[id as usize * d..(id as usize + 1) * d]);
            }
        }
        self.process(ws, &self.post, items)?;
        {
            let zlen = items * c.latent_steps() * c.hidden;
            let [x, bx] = ws.arena.get_many_mut([ws.x, ws.bx])?;
            x[..zlen].copy_from_slice(&bx[..zlen]);
        }
        let mut t = c.latent_steps();
        for (blocks, cv) in &self.up {
            self.res_blocks(ws, blocks, items, t)?;
            {
                // Row g of the stack becomes rows 2g and 2g+1: per-sequence nearest upsampling.
                let rows = items * t;
                let [x, y] = ws.arena.get_many_mut([ws.x, ws.y])?;
                conv::upsample_nearest(
                    &x[..rows * c.hidden],
                    c.hidden,
                    2,
                    &mut y[..2 * rows * c.hidden],
                )?;
                std::mem::swap(&mut ws.x, &mut ws.y);
            }
            t = self.conv(ws, cv, items, 2 * t)?;
        }
        self.conv(ws, &self.dec_out, items, t)?;
        deltas.copy_from_slice(&ws.arena.get(ws.x)?[..items * n_out]);
        Ok(())
    }

    /// Items in a batch input of `len` values, `per` per item, within capacity.
    fn batch_items(
        &self,
        ws: &Workspace,
        len: usize,
        per: usize,
        what: &'static str,
    ) -> Result<usize> {
        if len == 0 || !len.is_multiple_of(per) {
            return Err(RuntimeError::WrongSize {
                what,
                got: len,
                expected: per,
            });
        }
        let items = len / per;
        if items > ws.capacity {
            return Err(RuntimeError::WrongSize {
                what,
                got: len,
                expected: ws.capacity * per,
            });
        }
        Ok(items)
    }

    /// Token ids of `n` bimanual chunks of absolute actions (`n × chunk_len ×
    /// 2·action_dim`): each arm becomes in-chunk deltas; `ids` is `n × 2·tokens_per_arm`,
    /// left arm then right per chunk. `2n` must not exceed the workspace's capacity.
    pub fn encode_chunks(
        &self,
        ws: &mut Workspace,
        actions: &[f32],
        ids: &mut [u32],
    ) -> Result<()> {
        let c = &self.cfg;
        let (t, a) = (c.chunk_len, c.action_dim);
        let per = t * ARMS * a;
        let chunks = self.batch_items(ws, actions.len(), per, "bimanual chunks")?;
        self.batch_items(ws, ARMS * chunks * t * a, t * a, "bimanual chunks")?;
        if ids.len() != chunks * ARMS * self.tokens_per_arm() {
            return Err(RuntimeError::WrongSize {
                what: "token ids",
                got: ids.len(),
                expected: chunks * ARMS * self.tokens_per_arm(),
            });
        }
        check_finite("bimanual chunks", actions)?;
        let mut stage = std::mem::take(&mut ws.stage);
        for ch in 0..chunks {
            let src = &actions[ch * per..(ch + 1) * per];
            for arm in 0..ARMS {
                let dst = &mut stage[(ch * ARMS + arm) * t * a..][..t * a];
                for step in 0..t {
                    for j in 0..a {
                        dst[step * a + j] = src[step * ARMS * a + arm * a + j] - src[arm * a + j];
                    }
                }
            }
        }
        let r = self.encode_batch(ws, &stage[..chunks * ARMS * t * a], ids);
        ws.stage = stage;
        r
    }

    /// In-chunk deltas of both arms (`n × chunk_len × 2·action_dim`) from
    /// `n × 2·tokens_per_arm` ids (left then right per chunk).
    pub fn decode_chunks(&self, ws: &mut Workspace, ids: &[u32], deltas: &mut [f32]) -> Result<()> {
        let c = &self.cfg;
        let (t, a, n) = (c.chunk_len, c.action_dim, self.tokens_per_arm());
        let chunks = self.batch_items(ws, ids.len(), ARMS * n, "token ids")?;
        self.batch_items(ws, ARMS * chunks * n, n, "token ids")?;
        let per = t * ARMS * a;
        if deltas.len() != chunks * per {
            return Err(RuntimeError::WrongSize {
                what: "bimanual chunks",
                got: deltas.len(),
                expected: chunks * per,
            });
        }
        let mut stage = std::mem::take(&mut ws.stage);
        let r = self.decode_batch(ws, ids, &mut stage[..chunks * ARMS * t * a]);
        if r.is_ok() {
            for ch in 0..chunks {
                for arm in 0..ARMS {
                    let src = &stage[(ch * ARMS + arm) * t * a..][..t * a];
                    for step in 0..t {
                        let o = ch * per + step * ARMS * a + arm * a;
                        deltas[o..o + a].copy_from_slice(&src[step * a..(step + 1) * a]);
                    }
                }
            }
        }
        ws.stage = stage;
        r
    }

    /// [`M2Tok::encode_chunks`] for one chunk.
    pub fn encode_chunk(&self, ws: &mut Workspace, actions: &[f32], ids: &mut [u32]) -> Result<()> {
        self.encode_chunks(ws, actions, ids)
    }

    /// [`M2Tok::decode_chunks`] for one chunk.
    pub fn decode_chunk(&self, ws: &mut Workspace, ids: &[u32], deltas: &mut [f32]) -> Result<()> {
        self.decode_chunks(ws, ids, deltas)
    }
}

impl Workspace {
    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.arena.bytes()
    }
}
