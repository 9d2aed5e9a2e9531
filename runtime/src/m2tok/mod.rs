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

/// Arms of a bimanual chunk.
pub const ARMS: usize = 2;
/// Most values one arm's chunk may have (`chunk_len × action_dim`; the released 8 × 7 is 56),
/// so per-arm staging stays on the stack.
pub const MAX_ARM_CHUNK: usize = 1024;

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

/// Working buffers for one encode or decode at a time (one per thread).
pub struct Workspace {
    arena: Arena,
    x: Buf<f32>,
    y: Buf<f32>,
    ra: Buf<f32>,
    rh: Buf<f32>,
    scratch: Buf<f32>,
    norm: Buf<f32>,
    q: Buf<f32>,
    k: Buf<f32>,
    v: Buf<f32>,
    a: Buf<f32>,
    g: Buf<f32>,
    u: Buf<f32>,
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

    /// The config read from the file.
    pub fn config(&self) -> &M2TokConfig {
        &self.cfg
    }

    /// Tokens per arm and chunk (`latent_steps × quant_heads`).
    pub fn tokens_per_arm(&self) -> usize {
        self.cfg.tokens_per_arm()
    }

    /// The buffers one encode/decode needs, sized from the config.
    fn workspace_layout(&self) -> (ArenaLayout, [Buf<f32>; 12]) {
        let s = self.sizes;
        let mut l = ArenaLayout::new();
        let f = [
            l.add::<f32>("x", s.act),
            l.add::<f32>("y", s.act),
            l.add::<f32>("res_a", self.cfg.chunk_len * self.cfg.hidden),
            l.add::<f32>("res_hidden", s.res_hidden),
            l.add::<f32>("conv_scratch", s.conv_scratch),
            l.add::<f32>("norm", s.wide),
            l.add::<f32>("q", s.wide),
            l.add::<f32>("k", s.wide),
            l.add::<f32>("v", s.wide),
            l.add::<f32>("a", s.wide),
            l.add::<f32>("gate", s.wide),
            l.add::<f32>("up", s.wide),
        ];
        (l, f)
    }

    /// A workspace for this model (allocated once; reuse it for every call).
    pub fn workspace(&self) -> Result<Workspace> {
        let (l, [x, y, ra, rh, scratch, norm, q, k, v, a, g, u]) = self.workspace_layout();
        Ok(Workspace {
            arena: Arena::new(l)?,
            x,
            y,
            ra,
            rh,
            scratch,
            norm,
            q,
            k,
            v,
            a,
            g,
            u,
        })
    }

    fn process(&self, ws: &mut Workspace, layers: &[ProcessLayer<'_>]) -> Result<()> {
        let r = self.cfg.latent_steps();
        for p in layers {
            let [x, y, norm, q, k, v, a, g, u] = ws
                .arena
                .get_many_mut([ws.x, ws.y, ws.norm, ws.q, ws.k, ws.v, ws.a, ws.g, ws.u])?;
            p.forward(
                self.isa,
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
            std::mem::swap(&mut ws.x, &mut ws.y);
        }
        Ok(())
    }

    fn res_blocks(&self, ws: &mut Workspace, blocks: &[ResBlock<'_>], t: usize) -> Result<()> {
        for b in blocks {
            let [x, ra, rh, scratch] = ws.arena.get_many_mut([ws.x, ws.ra, ws.rh, ws.scratch])?;
            b.forward(self.isa, t, x, ra, rh, scratch)?;
        }
        Ok(())
    }

    fn conv(&self, ws: &mut Workspace, cv: &Conv<'_>, t_in: usize) -> Result<usize> {
        let [x, y, scratch] = ws.arena.get_many_mut([ws.x, ws.y, ws.scratch])?;
        cv.forward(self.isa, t_in, x, y, scratch)?;
        std::mem::swap(&mut ws.x, &mut ws.y);
        Ok(cv.t_out(t_in))
    }

    /// Token ids of one arm's chunk of deltas (`chunk_len × action_dim`, row-major) into
    /// `ids` (`tokens_per_arm` long).
    pub fn encode_arm(&self, ws: &mut Workspace, deltas: &[f32], ids: &mut [u32]) -> Result<()> {
        let c = &self.cfg;
        let n_in = c.chunk_len * c.action_dim;
        if deltas.len() != n_in {
            return Err(RuntimeError::WrongSize {
                what: "action chunk",
                got: deltas.len(),
                expected: n_in,
            });
        }
        if ids.len() != self.tokens_per_arm() {
            return Err(RuntimeError::WrongSize {
                what: "token ids",
                got: ids.len(),
                expected: self.tokens_per_arm(),
            });
        }
        check_finite("action chunk", deltas)?;
        ws.arena.get_mut(ws.x)?[..n_in].copy_from_slice(deltas);
        let mut t = self.conv(ws, &self.enc_in, c.chunk_len)?;
        activation::relu(self.isa, &mut ws.arena.get_mut(ws.x)?[..t * c.hidden]);
        for (d, blocks) in &self.down {
            t = self.conv(ws, d, t)?;
            self.res_blocks(ws, blocks, t)?;
        }
        self.conv(ws, &self.enc_out, t)?;
        self.process(ws, &self.quant)?;
        let shape = CodebookShape {
            batch: c.latent_steps(),
            heads: c.quant_heads,
            codes: c.codes,
            dim: c.code_dim,
        };
        let z = &ws.arena.get(ws.x)?[..c.latent_steps() * c.quant_heads * c.code_dim];
        codebook::nearest_codes(self.isa, &shape, z, &self.codebooks, ids)?;
        // The released quantizer offsets each head's ids by head · codes.
        for (i, id) in ids.iter_mut().enumerate() {
            *id += ((i % c.quant_heads) * c.codes) as u32;
        }
        Ok(())
    }

    /// One arm's chunk of deltas (`chunk_len × action_dim`) from its token ids.
    pub fn decode_arm(&self, ws: &mut Workspace, ids: &[u32], deltas: &mut [f32]) -> Result<()> {
        let c = &self.cfg;
        if ids.len() != self.tokens_per_arm() {
            return Err(RuntimeError::WrongSize {
                what: "token ids",
                got: ids.len(),
                expected: self.tokens_per_arm(),
            });
        }
        let n_out = c.chunk_len * c.action_dim;
        if deltas.len() != n_out {
            return Err(RuntimeError::WrongSize {
                what: "action chunk",
                got: deltas.len(),
                expected: n_out,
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
            let x = ws.arena.get_mut(ws.x)?;
            for (i, &id) in ids.iter().enumerate() {
                // Rows of head `h` start at h · codes, so the offset id indexes them directly.
                let row = &self.codebooks[id as usize * d..(id as usize + 1) * d];
                x[i * d..(i + 1) * d].copy_from_slice(row);
            }
        }
        self.process(ws, &self.post)?;
        let mut t = c.latent_steps();
        for (blocks, cv) in &self.up {
            self.res_blocks(ws, blocks, t)?;
            {
                let [x, y] = ws.arena.get_many_mut([ws.x, ws.y])?;
                conv::upsample_nearest(
                    &x[..t * c.hidden],
                    c.hidden,
                    2,
                    &mut y[..2 * t * c.hidden],
                )?;
                std::mem::swap(&mut ws.x, &mut ws.y);
            }
            t = self.conv(ws, cv, 2 * t)?;
        }
        self.conv(ws, &self.dec_out, t)?;
        deltas.copy_from_slice(&ws.arena.get(ws.x)?[..n_out]);
        Ok(())
    }

    /// Token ids of a bimanual chunk of absolute actions (`chunk_len × 2·action_dim`):
    /// each arm becomes in-chunk deltas and is encoded; `ids` holds left then right.
    pub fn encode_chunk(&self, ws: &mut Workspace, actions: &[f32], ids: &mut [u32]) -> Result<()> {
        let c = &self.cfg;
        let (t, a) = (c.chunk_len, c.action_dim);
        if actions.len() != t * ARMS * a {
            return Err(RuntimeError::WrongSize {
                what: "bimanual chunk",
                got: actions.len(),
                expected: t * ARMS * a,
            });
        }
        if ids.len() != ARMS * self.tokens_per_arm() {
            return Err(RuntimeError::WrongSize {
                what: "token ids",
                got: ids.len(),
                expected: ARMS * self.tokens_per_arm(),
            });
        }
        check_finite("bimanual chunk", actions)?;
        let n = self.tokens_per_arm();
        let mut deltas = [0.0f32; MAX_ARM_CHUNK];
        let m = t * a;
        if m > MAX_ARM_CHUNK {
            return Err(RuntimeError::WrongModel(format!(
                "chunk of {m} values per arm exceeds {MAX_ARM_CHUNK}"
            )));
        }
        for arm in 0..ARMS {
            for step in 0..t {
                for j in 0..a {
                    deltas[step * a + j] =
                        actions[step * ARMS * a + arm * a + j] - actions[arm * a + j];
                }
            }
            self.encode_arm(ws, &deltas[..m], &mut ids[arm * n..(arm + 1) * n])?;
        }
        Ok(())
    }

    /// In-chunk deltas of both arms (`chunk_len × 2·action_dim`) from `2 · tokens_per_arm`
    /// ids (left then right).
    pub fn decode_chunk(&self, ws: &mut Workspace, ids: &[u32], deltas: &mut [f32]) -> Result<()> {
        let c = &self.cfg;
        let (t, a, n) = (c.chunk_len, c.action_dim, self.tokens_per_arm());
        if ids.len() != ARMS * n {
            return Err(RuntimeError::WrongSize {
                what: "token ids",
                got: ids.len(),
                expected: ARMS * n,
            });
        }
        if deltas.len() != t * ARMS * a {
            return Err(RuntimeError::WrongSize {
                what: "bimanual chunk",
                got: deltas.len(),
                expected: t * ARMS * a,
            });
        }
        let mut arm_out = [0.0f32; MAX_ARM_CHUNK];
        if t * a > MAX_ARM_CHUNK {
            return Err(RuntimeError::WrongModel(format!(
                "chunk of {} values per arm exceeds {MAX_ARM_CHUNK}",
                t * a
            )));
        }
        for arm in 0..ARMS {
            self.decode_arm(ws, &ids[arm * n..(arm + 1) * n], &mut arm_out[..t * a])?;
            for step in 0..t {
                deltas[step * ARMS * a + arm * a..step * ARMS * a + (arm + 1) * a]
                    .copy_from_slice(&arm_out[step * a..(step + 1) * a]);
            }
        }
        Ok(())
    }
}

impl Workspace {
    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.arena.bytes()
    }
}
