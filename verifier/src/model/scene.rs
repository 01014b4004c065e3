//! The dual-path 3D-injected scene encoding (the paper's D3SE) and the geometry-guided local
//! aggregation (GLA), with the two aggregation ablations.
//!
//! Input: the vision encoder's patch tokens `X` (`[N, d]`) and one 3D point per patch
//! ([`PatchPoints`], robot base frame). Output: geometry tokens `X_geo = Projection(P')`
//! (`[N, D]`, in the decoder's width) and the aggregated visual tokens (`[S, d]`, still in the
//! vision width; the multimodal projector maps them to `D`), where `P' = MLP(gamma(P))` and
//! `X_vis = X + P'`. Only differentiable candle operations touch trainable weights; the index
//! work (FPS, ball query, voxels) is done on plain arrays and enters as constant tensors.

use candle_core::{Result, Tensor};
use candle_nn::{linear, linear_no_bias, Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::geometry::{ball_query, farthest_point_sampling, voxel_groups, PatchPoints};

/// How the spatially-enriched visual tokens are reduced to the tokens the decoder sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Aggregation {
    /// FPS seeds, each summing its ball neighbourhood through the learned kernel `g` and
    /// projection `W` (the paper's GLA).
    Gla,
    /// FPS seeds without aggregation (ablation).
    Fps,
    /// The mean of the tokens in each occupied voxel (ablation).
    Voxel,
}

/// Hyper-parameters of the scene encoding.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    /// Width of the vision tokens, and so of the geometry embedding `P'`.
    pub vision_width: usize,
    /// Width of the decoder's embeddings, the width of the geometry tokens.
    pub decoder_width: usize,
    /// Sinusoidal frequencies per coordinate; `gamma(P)` has `3 + 6 * pe_frequencies` values.
    pub pe_frequencies: usize,
    /// Wavelength of the lowest frequency, metres; the others halve it in turn.
    pub pe_wavelength_m: f32,
    /// Hidden width of the two-layer position-encoding MLP.
    pub pe_hidden: usize,
    /// Seed tokens kept by FPS (GLA and FPS-only).
    pub seeds: usize,
    /// Ball-query radius, metres.
    pub radius_m: f32,
    /// Most neighbours per seed (the nearest are kept).
    pub max_neighbours: usize,
    /// Hidden width of the spatial kernel `g`.
    pub kernel_hidden: usize,
    /// Voxel side for the voxel ablation, metres.
    pub voxel_m: f32,
    pub aggregation: Aggregation,
    /// The 3D position encoding (`P'`, geometry tokens, `X + P'`); off is the `no-d3se`
    /// ablation. Aggregation still uses the 3D points.
    pub d3se: bool,
    /// Points per patch side for the position encoding: with `s > 1` a patch's `P'` is the
    /// mean of `MLP(gamma(p))` over the median points of its `s x s` sub-cells, so that a
    /// patch half covered by an object says so; `1` (the paper's) encodes the patch's one
    /// median point. A patch spans about 8 cm of the table in the tiny configuration, wider
    /// than the objects it has to grasp. Aggregation always uses the patches' own points.
    #[serde(default = "one")]
    pub sub_points: usize,
    /// Each GLA token is its seed's own spatially-enriched token plus the aggregation of its
    /// neighbourhood, `x~_j = x_j + sum over i in N(j) of g(p_i - p_j) * W x_i`, so that with
    /// `W` and the position encoding's output layer started at zero the decoder first sees the
    /// seed patches' tokens as the vision tower gave them, in the patches' raster order (FPS's
    /// own order otherwise), and the 3D path can only add to them. Off is the paper's formula,
    /// whose fresh `W` replaces those tokens at the start.
    #[serde(default)]
    pub residual: bool,
}

fn one() -> usize {
    1
}

/// `gamma(P)`: the coordinates themselves, then `sin` and `cos` of each coordinate times
/// `2 pi 2^f / wavelength` for `f` in `0..frequencies`. `[N, 3]` to `[N, 3 + 6F]`.
pub fn sinusoidal(points: &Tensor, frequencies: usize, wavelength_m: f32) -> Result<Tensor> {
    let n = points.dim(0)?;
    let w: Vec<f32> = (0..frequencies)
        .map(|f| 2.0 * std::f32::consts::PI * (1u32 << f) as f32 / wavelength_m)
        .collect();
    let w = Tensor::from_vec(w, (1, 1, frequencies), points.device())?;
    let angles = points.unsqueeze(2)?.broadcast_mul(&w)?; // [N, 3, F]
    let enc = Tensor::cat(&[angles.sin()?, angles.cos()?], 2)?.reshape((n, 6 * frequencies))?;
    Tensor::cat(&[points.clone(), enc], 1)
}

/// `P' = MLP(gamma(P))`.
pub struct PositionEncoding {
    l1: Linear,
    l2: Linear,
    frequencies: usize,
    wavelength_m: f32,
}

impl PositionEncoding {
    pub fn new(cfg: &SceneConfig, vb: VarBuilder) -> Result<Self> {
        let input = 3 + 6 * cfg.pe_frequencies;
        Ok(PositionEncoding {
            l1: linear(input, cfg.pe_hidden, vb.pp("fc1"))?,
            l2: linear(cfg.pe_hidden, cfg.vision_width, vb.pp("fc2"))?,
            frequencies: cfg.pe_frequencies,
            wavelength_m: cfg.pe_wavelength_m,
        })
    }

    pub fn forward(&self, points: &Tensor) -> Result<Tensor> {
        let g = sinusoidal(points, self.frequencies, self.wavelength_m)?;
        self.l2.forward(&self.l1.forward(&g)?.gelu()?)
    }
}

/// The weights that a scene encoding with [`SceneConfig::residual`] starts at zero, as prefixes
/// below the encoder's own: the aggregation's projection `W` and the position encoding's
/// output layer. With them at zero the encoding passes the seed patches' tokens through.
pub const RESIDUAL_ZERO_START: [&str; 2] = ["aggregation.proj.", "position_encoding.fc2."];

/// The GLA weights: the kernel `g` (offset to per-channel weights) and the projection `W`.
pub struct LocalAggregation {
    g1: Linear,
    g2: Linear,
    w: Linear,
}

impl LocalAggregation {
    pub fn new(cfg: &SceneConfig, vb: VarBuilder) -> Result<Self> {
        Ok(LocalAggregation {
            g1: linear(3, cfg.kernel_hidden, vb.pp("kernel.fc1"))?,
            g2: linear(cfg.kernel_hidden, cfg.vision_width, vb.pp("kernel.fc2"))?,
            w: linear_no_bias(cfg.vision_width, cfg.vision_width, vb.pp("proj"))?,
        })
    }

    /// `x~_j = sum over i in N(j) of g(p_i - p_j) * W x_i`, with `g` giving one weight per
    /// channel. `x_vis` is `[N, d]`; returns `[seeds, d]`.
    pub fn forward(
        &self,
        x_vis: &Tensor,
        patches: &PatchPoints,
        seeds: &[usize],
        cfg: &SceneConfig,
    ) -> Result<Tensor> {
        let dev = x_vis.device();
        let (s, m) = (seeds.len(), cfg.max_neighbours.max(1));
        let hoods = ball_query(&patches.points, &patches.valid, seeds, cfg.radius_m, m);
        let mut index = Vec::with_capacity(s * m);
        let mut mask = Vec::with_capacity(s * m);
        let mut offsets = Vec::with_capacity(s * m * 3);
        for (seed, hood) in seeds.iter().zip(&hoods) {
            let p = patches.points[*seed];
            for slot in 0..m {
                // Padding slots repeat the seed and are masked out of the sum.
                let (i, on) = match hood.get(slot) {
                    Some(&i) => (i, 1.0f32),
                    None => (*seed, 0.0),
                };
                index.push(i as u32);
                mask.push(on);
                offsets.extend((0..3).map(|a| (patches.points[i][a] - p[a]) * on));
            }
        }
        let index = Tensor::from_vec(index, s * m, dev)?;
        let mask = Tensor::from_vec(mask, (s, m, 1), dev)?;
        let offsets = Tensor::from_vec(offsets, (s * m, 3), dev)?;
        let wx = self
            .w
            .forward(x_vis)?
            .index_select(&index, 0)?
            .reshape((s, m, ()))?;
        let g = self
            .g2
            .forward(&self.g1.forward(&offsets)?.gelu()?)?
            .reshape((s, m, ()))?;
        let aggregated = g.mul(&wx)?.broadcast_mul(&mask)?.sum(1)?;
        if !cfg.residual {
            return Ok(aggregated);
        }
        let own = Tensor::from_vec(seeds.iter().map(|&i| i as u32).collect(), s, dev)?;
        aggregated.add(&x_vis.index_select(&own, 0)?)
    }
}

/// The scene tokens of one observation.
pub struct SceneTokens {
    /// `X_geo`, `[N, decoder_width]`; absent without D3SE or without depth.
    pub geometry: Option<Tensor>,
    /// The aggregated spatially-enriched visual tokens, `[S, vision_width]`.
    pub visual: Tensor,
}

/// D3SE plus aggregation.
pub struct SceneEncoder {
    cfg: SceneConfig,
    pe: Option<PositionEncoding>,
    geometry_projection: Option<Linear>,
    gla: Option<LocalAggregation>,
}

impl SceneEncoder {
    /// Builds the encoder; only the weights the configuration uses are created or loaded.
    pub fn new(cfg: SceneConfig, vb: VarBuilder) -> Result<Self> {
        let (pe, geometry_projection) = if cfg.d3se {
            (
                Some(PositionEncoding::new(&cfg, vb.pp("position_encoding"))?),
                Some(linear(
                    cfg.vision_width,
                    cfg.decoder_width,
                    vb.pp("geometry_projection"),
                )?),
            )
        } else {
            (None, None)
        };
        let gla = match cfg.aggregation {
            Aggregation::Gla => Some(LocalAggregation::new(&cfg, vb.pp("aggregation"))?),
            Aggregation::Fps | Aggregation::Voxel => None,
        };
        Ok(SceneEncoder {
            cfg,
            pe,
            geometry_projection,
            gla,
        })
    }

    pub fn config(&self) -> &SceneConfig {
        &self.cfg
    }

    /// Points in the robot base frame (`[n, 3]`) embedded as the geometry tokens embed the
    /// patches' points, `proj(MLP(gamma(P)))`, `[n, decoder_width]`; `None` without D3SE.
    pub fn embed_points(&self, points: &Tensor) -> Result<Option<Tensor>> {
        match (&self.pe, &self.geometry_projection) {
            (Some(pe), Some(proj)) => Ok(Some(proj.forward(&pe.forward(points)?)?)),
            _ => Ok(None),
        }
    }

    /// Encodes the scene. `vision` is `[N, vision_width]`, one token per patch of `patches`;
    /// without `patches` (the `no-depth` ablation) the visual tokens pass through unchanged.
    /// With `sub_points = s > 1`, `sub_patches` is the same scene's point grid `s` times finer
    /// on each side (see [`SceneConfig::sub_points`]).
    pub fn forward(
        &self,
        vision: &Tensor,
        patches: Option<&PatchPoints>,
        sub_patches: Option<&PatchPoints>,
    ) -> Result<SceneTokens> {
        let Some(patches) = patches else {
            return Ok(SceneTokens {
                geometry: None,
                visual: vision.clone(),
            });
        };
        let n = vision.dim(0)?;
        assert_eq!(n, patches.points.len(), "one 3D point per vision token");
        let dev = vision.device();
        let mut x_vis = vision.clone();
        let mut geometry = None;
        if let (Some(pe), Some(proj)) = (&self.pe, &self.geometry_projection) {
            let p_prime = match self.cfg.sub_points {
                0 | 1 => masked_encoding(pe, patches, dev)?,
                s => {
                    let fine = sub_patches.ok_or_else(|| {
                        candle_core::Error::Msg(format!(
                            "sub_points {s} needs the {s}x finer point grid"
                        ))
                    })?;
                    sub_patch_encoding(pe, patches, fine, s, dev)?
                }
            };
            x_vis = x_vis.add(&p_prime)?;
            geometry = Some(proj.forward(&p_prime)?);
        }
        let visual = match self.cfg.aggregation {
            Aggregation::Gla | Aggregation::Fps => {
                let mut seeds = seeds(patches, self.cfg.seeds);
                if self.cfg.residual {
                    // In the patches' raster order, the order the policy's decoder read them in.
                    seeds.sort_unstable();
                }
                match &self.gla {
                    Some(gla) => gla.forward(&x_vis, patches, &seeds, &self.cfg)?,
                    None => x_vis.index_select(
                        &Tensor::from_vec(
                            seeds.iter().map(|&i| i as u32).collect(),
                            seeds.len(),
                            dev,
                        )?,
                        0,
                    )?,
                }
            }
            Aggregation::Voxel => voxel_mean(&x_vis, patches, self.cfg.voxel_m)?,
        };
        Ok(SceneTokens { geometry, visual })
    }
}

/// `MLP(gamma(p))` of each point of `points`, `[n, vision_width]`. Points without depth get
/// no geometry embedding (zeros) rather than that of a point at the base origin.
fn masked_encoding(
    pe: &PositionEncoding,
    points: &PatchPoints,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    let n = points.points.len();
    let flat: Vec<f32> = points.points.iter().flatten().copied().collect();
    let valid: Vec<f32> = points.valid.iter().map(|v| *v as u8 as f32).collect();
    pe.forward(&Tensor::from_vec(flat, (n, 3), dev)?)?
        .broadcast_mul(&Tensor::from_vec(valid, (n, 1), dev)?)
}

/// Each patch's mean of `MLP(gamma(p))` over its valid sub-cell points; zeros for a patch
/// without any. `fine` is the grid `s` times finer than `patches` on each side.
fn sub_patch_encoding(
    pe: &PositionEncoding,
    patches: &PatchPoints,
    fine: &PatchPoints,
    s: usize,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    let (gw, gh) = (patches.grid_w, patches.grid_h);
    if fine.grid_w != gw * s || fine.grid_h != gh * s {
        candle_core::bail!(
            "a {}x{} sub-point grid for {gw}x{gh} patches and sub_points {s}",
            fine.grid_w,
            fine.grid_h
        );
    }
    let encoded = masked_encoding(pe, fine, dev)?;
    // Gather the sub-cells patch by patch, then average over the valid ones.
    let mut order = Vec::with_capacity(fine.points.len());
    let mut counts = Vec::with_capacity(gw * gh);
    for i in 0..gh {
        for j in 0..gw {
            let mut count = 0u32;
            for a in 0..s {
                for b in 0..s {
                    let idx = (i * s + a) * fine.grid_w + j * s + b;
                    order.push(idx as u32);
                    count += fine.valid[idx] as u32;
                }
            }
            counts.push(1.0 / count.max(1) as f32);
        }
    }
    let n = gw * gh;
    encoded
        .index_select(&Tensor::from_vec(order, n * s * s, dev)?, 0)?
        .reshape((n, s * s, ()))?
        .sum(1)?
        .broadcast_mul(&Tensor::from_vec(counts, (n, 1), dev)?)
}

/// FPS seeds over the valid patch points; a scene without any valid depth falls back to
/// evenly spaced patches, so the token count stays fixed and nothing is NaN.
fn seeds(patches: &PatchPoints, n: usize) -> Vec<usize> {
    let seeds = farthest_point_sampling(&patches.points, &patches.valid, n);
    if !seeds.is_empty() {
        return seeds;
    }
    let total = patches.points.len();
    let n = n.min(total).max(1);
    (0..n).map(|j| j * total / n).collect()
}

/// The mean token of each occupied voxel, as one averaging matrix product; a scene without
/// valid depth yields one token, the mean of all.
fn voxel_mean(x_vis: &Tensor, patches: &PatchPoints, voxel_m: f32) -> Result<Tensor> {
    let n = x_vis.dim(0)?;
    let mut groups = voxel_groups(&patches.points, &patches.valid, voxel_m);
    if groups.is_empty() {
        groups = vec![(0..n).collect()];
    }
    let mut a = vec![0f32; groups.len() * n];
    for (g, members) in groups.iter().enumerate() {
        for &i in members {
            a[g * n + i] = 1.0 / members.len() as f32;
        }
    }
    Tensor::from_vec(a, (groups.len(), n), x_vis.device())?
        .to_dtype(x_vis.dtype())?
        .matmul(x_vis)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn cfg(aggregation: Aggregation, d3se: bool) -> SceneConfig {
        SceneConfig {
            vision_width: 16,
            decoder_width: 24,
            pe_frequencies: 4,
            pe_wavelength_m: 2.0,
            pe_hidden: 32,
            seeds: 8,
            radius_m: 0.15,
            max_neighbours: 6,
            kernel_hidden: 8,
            voxel_m: 0.1,
            aggregation,
            d3se,
            sub_points: 1,
            residual: false,
        }
    }

    /// A 6x6 patch grid on a tilted plane, with two patches missing depth.
    fn patches() -> PatchPoints {
        let mut points = vec![];
        let mut valid = vec![];
        for i in 0..6 {
            for j in 0..6 {
                points.push([
                    0.3 + 0.05 * j as f32,
                    -0.15 + 0.05 * i as f32,
                    0.02 * i as f32,
                ]);
                valid.push(!(i == 2 && (j == 3 || j == 4)));
            }
        }
        for (p, v) in points.iter_mut().zip(&valid) {
            if !v {
                *p = [0.0; 3];
            }
        }
        PatchPoints {
            grid_w: 6,
            grid_h: 6,
            points,
            valid,
        }
    }

    fn vision(dev: &Device) -> Tensor {
        Tensor::randn(0f32, 1.0, (36, 16), dev).unwrap()
    }

    #[test]
    fn sinusoidal_encoding_has_the_documented_layout() {
        let p = Tensor::new(&[[0.5f32, 0.0, 0.25]], &Device::Cpu).unwrap();
        let g = sinusoidal(&p, 2, 1.0).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(g[0].len(), 3 + 12);
        assert_eq!(&g[0][..3], &[0.5, 0.0, 0.25]);
        // sin(2 pi * 0.5) for x at f = 0 is 0; cos(2 pi * 2 * 0.25) for z at f = 1 is -1.
        assert!(g[0][3].abs() < 1e-5);
        assert!((g[0][3 + 6 + 5] + 1.0).abs() < 1e-5, "{:?}", g[0]);
    }

    #[test]
    fn every_variant_builds_and_yields_finite_tokens() {
        let dev = Device::Cpu;
        let x = vision(&dev);
        let p = patches();
        for (agg, d3se, expect_rows) in [
            (Aggregation::Gla, true, Some(8)),
            (Aggregation::Fps, true, Some(8)),
            (Aggregation::Voxel, true, None),
            (Aggregation::Gla, false, Some(8)),
        ] {
            let vm = VarMap::new();
            let enc = SceneEncoder::new(
                cfg(agg, d3se),
                VarBuilder::from_varmap(&vm, DType::F32, &dev),
            )
            .unwrap();
            let t = enc.forward(&x, Some(&p), None).unwrap();
            let rows = t.visual.dim(0).unwrap();
            if let Some(r) = expect_rows {
                assert_eq!(rows, r, "{agg:?}");
            }
            assert_eq!(t.visual.dim(1).unwrap(), 16);
            assert!(t
                .visual
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .all(|v| v.is_finite()));
            assert_eq!(t.geometry.is_some(), d3se);
            if let Some(g) = &t.geometry {
                assert_eq!(g.dims(), &[36, 24]);
            }
        }
        // no-depth: the tokens pass through.
        let vm = VarMap::new();
        let enc = SceneEncoder::new(
            cfg(Aggregation::Gla, true),
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .unwrap();
        let t = enc.forward(&x, None, None).unwrap();
        assert_eq!(t.visual.dims(), &[36, 16]);
        assert!(t.geometry.is_none());
    }

    #[test]
    fn a_scene_without_depth_still_yields_finite_tokens() {
        let dev = Device::Cpu;
        let mut p = patches();
        p.valid.iter_mut().for_each(|v| *v = false);
        p.points.iter_mut().for_each(|q| *q = [0.0; 3]);
        for agg in [Aggregation::Gla, Aggregation::Fps, Aggregation::Voxel] {
            let vm = VarMap::new();
            let enc = SceneEncoder::new(
                cfg(agg, true),
                VarBuilder::from_varmap(&vm, DType::F32, &dev),
            )
            .unwrap();
            let t = enc.forward(&vision(&dev), Some(&p), None).unwrap();
            assert!(
                t.visual
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .all(|v| v.is_finite()),
                "{agg:?}"
            );
        }
    }

    #[test]
    fn gradients_reach_the_position_encoding_projection_kernel_and_w() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = SceneEncoder::new(
            cfg(Aggregation::Gla, true),
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .unwrap();
        let t = enc.forward(&vision(&dev), Some(&patches()), None).unwrap();
        let loss = (t.visual.sqr().unwrap().sum_all().unwrap()
            + t.geometry.unwrap().sqr().unwrap().sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        assert_eq!(names.len(), 11, "{names:?}");
        for (name, var) in data.iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let norm = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0 && norm.is_finite(), "{name}: |grad|^2 = {norm}");
        }
    }

    /// `patches` on a grid `s` times finer: every sub-cell repeats its patch's point.
    fn refined(p: &PatchPoints, s: usize) -> PatchPoints {
        let (w, h) = (p.grid_w * s, p.grid_h * s);
        let mut points = Vec::with_capacity(w * h);
        let mut valid = Vec::with_capacity(w * h);
        for r in 0..h {
            for c in 0..w {
                let i = (r / s) * p.grid_w + c / s;
                points.push(p.points[i]);
                valid.push(p.valid[i]);
            }
        }
        PatchPoints {
            grid_w: w,
            grid_h: h,
            points,
            valid,
        }
    }

    #[test]
    fn a_residual_encoding_started_at_zero_passes_the_seed_tokens_through() {
        let dev = Device::Cpu;
        let x = vision(&dev);
        let p = patches();
        let visual = |residual: bool| {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let config = SceneConfig {
                residual,
                ..cfg(Aggregation::Gla, true)
            };
            let enc = SceneEncoder::new(config, vb).unwrap();
            for (name, var) in vm.data().lock().unwrap().iter() {
                if RESIDUAL_ZERO_START.iter().any(|z| name.starts_with(z)) {
                    var.set(&var.zeros_like().unwrap()).unwrap();
                }
            }
            let out = enc.forward(&x, Some(&p), None).unwrap();
            // The geometry tokens are then the projection's bias alone, the same for every patch.
            let geometry = out.geometry.unwrap().to_vec2::<f32>().unwrap();
            assert!(geometry.iter().all(|row| row == &geometry[0]));
            out.visual.to_vec2::<f32>().unwrap()
        };
        let mut kept = seeds(&p, 8);
        kept.sort_unstable();
        let seed_tokens = x
            .index_select(
                &Tensor::from_vec(kept.iter().map(|&i| i as u32).collect(), 8, &dev).unwrap(),
                0,
            )
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(visual(true), seed_tokens);
        // The paper's formula with the same weights gives nothing of the image at the start.
        assert!(visual(false).iter().flatten().all(|v| *v == 0.0));
    }

    #[test]
    fn sub_points_average_the_encoding_of_each_patchs_sub_cells() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let coarse = SceneEncoder::new(cfg(Aggregation::Gla, true), vb.clone()).unwrap();
        let fine_cfg = SceneConfig {
            sub_points: 2,
            ..cfg(Aggregation::Gla, true)
        };
        // The same VarMap: both encoders share their weights.
        let fine = SceneEncoder::new(fine_cfg, vb).unwrap();
        let x = vision(&dev);
        let geometry = |enc: &SceneEncoder, p: &PatchPoints, sub: Option<&PatchPoints>| {
            enc.forward(&x, Some(p), sub)
                .unwrap()
                .geometry
                .unwrap()
                .to_vec2::<f32>()
                .unwrap()
        };
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(u, v)| (u - v).abs() < 1e-4);
        let p = patches();
        let want = geometry(&coarse, &p, None);

        // Sub-cells that repeat their patch's point, one of them without depth: the mean over
        // the valid ones is the patch's own encoding.
        let mut sub = refined(&p, 2);
        sub.valid[0] = false;
        sub.points[0] = [0.0; 3];
        let got = geometry(&fine, &p, Some(&sub));
        for (g, w) in got.iter().zip(&want) {
            assert!(close(g, w));
        }

        // A patch whose sub-cells hold two different points gets the mean of their
        // encodings (the projection is affine, so the mean of the two geometry tokens).
        let (q1, q2) = ([0.4f32, 0.0, 0.0], [0.4f32, 0.0, 0.12]);
        let (row, col) = (1usize, 1usize);
        let patch = row * p.grid_w + col;
        let mut sub = refined(&p, 2);
        for (a, b, q) in [(0, 0, q1), (0, 1, q1), (1, 0, q2), (1, 1, q2)] {
            sub.points[(row * 2 + a) * sub.grid_w + col * 2 + b] = q;
        }
        let got = geometry(&fine, &p, Some(&sub));
        let with = |q: [f32; 3]| {
            let mut one = p.clone();
            one.points[patch] = q;
            geometry(&coarse, &one, None)[patch].clone()
        };
        let mean: Vec<f32> = with(q1)
            .iter()
            .zip(&with(q2))
            .map(|(a, b)| (a + b) / 2.0)
            .collect();
        assert!(close(&got[patch], &mean));
        assert!(
            !close(&got[patch], &want[patch]),
            "the sub-cells changed nothing"
        );
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            if i != patch {
                assert!(close(g, w), "patch {i} changed");
            }
        }

        // A grid of the wrong size is an error, not a silent misreading.
        assert!(fine.forward(&x, Some(&p), Some(&refined(&p, 3))).is_err());
        assert!(fine.forward(&x, Some(&p), None).is_err());
    }

    #[test]
    fn gla_sums_exactly_the_ball_neighbourhood() {
        // With W = identity and g = 1 (kernel weights 0, bias 1), each seed's token is the
        // sum of its neighbours' tokens.
        let dev = Device::Cpu;
        let c = cfg(Aggregation::Gla, false);
        let vm = VarMap::new();
        let gla =
            LocalAggregation::new(&c, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        {
            let data = vm.data().lock().unwrap();
            for (name, var) in data.iter() {
                let t = match name.as_str() {
                    "proj.weight" => Tensor::eye(16, DType::F32, &dev).unwrap(),
                    "kernel.fc2.bias" => Tensor::ones(16, DType::F32, &dev).unwrap(),
                    _ => var.as_tensor().zeros_like().unwrap(),
                };
                var.set(&t).unwrap();
            }
        }
        let p = patches();
        let x = vision(&dev);
        let seeds = [0usize, 20, 35];
        let out = gla
            .forward(&x, &p, &seeds, &c)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let hoods = ball_query(&p.points, &p.valid, &seeds, c.radius_m, c.max_neighbours);
        let xs = x.to_vec2::<f32>().unwrap();
        for (j, hood) in hoods.iter().enumerate() {
            for ch in 0..16 {
                let want: f32 = hood.iter().map(|&i| xs[i][ch]).sum();
                assert!((out[j][ch] - want).abs() < 1e-4, "seed {j} channel {ch}");
            }
        }
    }
}
