//! A pinhole camera and a ray-casting renderer: RGB with Lambert shading and cast shadows, and
//! metric depth.
//!
//! Every pixel casts the ray through its centre, `(u + 0.5, v + 0.5)`, against the world's
//! parts with parry's exact shape queries, which is what lets the tests check depth against
//! known surfaces to the millimetre. Each part is first bounded on screen, so a pixel only
//! tests the few parts whose bounds cover it. From the surface it hits, a second ray towards
//! the light decides whether another part shadows it. The shadows matter beyond looks: from a
//! single camera, the gap between the gripper and its shadow is what shows how high the
//! gripper is above the table or an object, as it does for a real RGB-only policy.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rapier3d::parry::query::{Ray, RayCast};
use serde::{Deserialize, Serialize};
use verispace_common::Intrinsics;

use crate::objects::Part;

/// A pinhole camera: intrinsics and its pose in the robot base frame (optical frame: x right,
/// y down, z forward), the conventions of the observation message.
#[derive(Clone, Debug)]
pub struct PinholeCamera {
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    pub cam_to_base: Isometry3<f32>,
}

/// Where the third-person camera stands and what it looks at.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Horizontal field of view, degrees.
    pub fov_deg: f32,
    /// Camera position, metres, base frame.
    pub eye: [f32; 3],
    /// The point the optical axis passes through, metres, base frame.
    pub look_at: [f32; 3],
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 224,
            height: 224,
            fov_deg: 50.0,
            eye: [0.9, 0.0, 0.5],
            look_at: [0.4, 0.0, 0.02],
        }
    }
}

impl PinholeCamera {
    /// The camera `config` describes.
    pub fn new(config: &CameraConfig) -> PinholeCamera {
        let f = config.width as f32 / 2.0 / (config.fov_deg.to_radians() / 2.0).tan();
        let eye = Point3::from(config.eye);
        let target = Point3::from(config.look_at);
        PinholeCamera {
            width: config.width,
            height: config.height,
            intrinsics: Intrinsics {
                fx: f,
                fy: f,
                cx: config.width as f32 / 2.0,
                cy: config.height as f32 / 2.0,
            },
            cam_to_base: look_at(eye, target),
        }
    }

    /// The camera an observation's calibration describes: intrinsics `[fx, fy, cx, cy]` and the
    /// camera-to-base transform, 4x4 row-major (as demonstrations store them).
    pub fn from_calibration(
        width: usize,
        height: usize,
        intrinsics: [f32; 4],
        extrinsics: &[f32; 16],
    ) -> PinholeCamera {
        let m = Matrix3::from_fn(|r, c| extrinsics[r * 4 + c]);
        let rotation = UnitQuaternion::from_matrix(&m);
        PinholeCamera {
            width,
            height,
            intrinsics: Intrinsics {
                fx: intrinsics[0],
                fy: intrinsics[1],
                cx: intrinsics[2],
                cy: intrinsics[3],
            },
            cam_to_base: Isometry3::from_parts(
                Translation3::new(extrinsics[3], extrinsics[7], extrinsics[11]),
                rotation,
            ),
        }
    }

    /// This camera with its pose perturbed: the eye and the look-at point each moved by up to
    /// `metres` on every axis.
    pub fn jittered(config: &CameraConfig, metres: f32, rng: &mut StdRng) -> PinholeCamera {
        let mut c = config.clone();
        for i in 0..3 {
            c.eye[i] += rng.random_range(-metres..=metres);
            c.look_at[i] += rng.random_range(-metres..=metres);
        }
        PinholeCamera::new(&c)
    }

    /// The camera-to-base transform, row-major 4x4, as the observation carries it.
    pub fn extrinsics(&self) -> [f32; 16] {
        let m = self.cam_to_base.to_homogeneous();
        let mut out = [0.0; 16];
        for r in 0..4 {
            for c in 0..4 {
                out[r * 4 + c] = m[(r, c)];
            }
        }
        out
    }

    /// The pixel coordinates `(u, v)` a base-frame point projects to, and its depth.
    pub fn project(&self, p: &Point3<f32>) -> Option<(f32, f32, f32)> {
        let c = self.cam_to_base.inverse_transform_point(p);
        (c.z > 1e-6).then(|| {
            let k = &self.intrinsics;
            (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy, c.z)
        })
    }
}

/// The optical-frame pose of a camera at `eye` looking at `target`, with the base frame's z up.
fn look_at(eye: Point3<f32>, target: Point3<f32>) -> Isometry3<f32> {
    let z = (target - eye).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// One rendered frame.
#[derive(Clone, Debug)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// Row-major RGB, `height * width * 3` bytes.
    pub rgb: Vec<u8>,
    /// Row-major z-depth along the optical axis, metres; `0` where nothing was hit.
    pub depth: Vec<f32>,
}

/// The direction light comes from, base frame (normalised when used). It comes from behind
/// the table and from the side, so that shadows fall towards the camera and sideways, where
/// the camera sees them beside what casts them rather than hidden behind it: the gap between
/// the gripper and its shadow is the single camera's cue to the gripper's height.
const LIGHT: [f32; 3] = [-0.3, 0.6, 1.0];

/// Where the shadow of `point` falls on the table plane (`z = 0`): the point moved away from
/// the light until it meets the table. It is exact for a shadow on the table; on top of an
/// object the real shadow lies closer to the point, by the object's height times the light's
/// slant (at most a few centimetres here).
pub fn table_shadow(point: Point3<f32>) -> Point3<f32> {
    let light = Vector3::from(LIGHT);
    point - light * (point.z / light.z)
}
const AMBIENT: f32 = 0.4;
const BACKGROUND: [f32; 3] = [0.2, 0.2, 0.22];

struct Prepared<'a> {
    part: &'a Part,
    /// Ray origin in the part's frame (the camera centre).
    origin: Point3<f32>,
    /// Maps a camera-frame ray direction into the part's frame.
    to_local: Matrix3<f32>,
    /// The part's rotation, to bring normals back to the base frame.
    rotation: Matrix3<f32>,
    /// Screen bounds `[u0, u1) x [v0, v1)` that the part can cover.
    bounds: [usize; 4],
    /// The part's pose, for shadow rays cast in the base frame.
    pose: Isometry3<f32>,
    /// The part's bounding box in the base frame, to skip shadow rays that miss it.
    world_aabb: rapier3d::parry::bounding_volume::Aabb,
}

/// Renders `parts` through `camera`.
pub fn render(camera: &PinholeCamera, parts: &[(Part, Isometry3<f32>)]) -> Frame {
    let (w, h) = (camera.width, camera.height);
    let k = camera.intrinsics;
    let cam_rot = camera
        .cam_to_base
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let cam_origin = Point3::from(camera.cam_to_base.translation.vector);
    let prepared: Vec<Prepared> = parts
        .iter()
        .map(|(part, pose)| {
            let inv = pose.inverse();
            let rotation = pose.rotation.to_rotation_matrix().into_inner();
            Prepared {
                part,
                origin: inv * cam_origin,
                to_local: rotation.transpose() * cam_rot,
                rotation,
                bounds: screen_bounds(camera, part, pose),
                pose: *pose,
                world_aabb: part.shape.compute_aabb(pose),
            }
        })
        .collect();
    let light = Vector3::from(LIGHT).normalize();
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0.0f32; w * h];
    for v in 0..h {
        let dy = (v as f32 + 0.5 - k.cy) / k.fy;
        for u in 0..w {
            let dir_cam = Vector3::new((u as f32 + 0.5 - k.cx) / k.fx, dy, 1.0);
            let mut best = f32::INFINITY;
            let mut lit: Option<(usize, Vector3<f32>, f32)> = None;
            for (j, p) in prepared.iter().enumerate() {
                let [u0, u1, v0, v1] = p.bounds;
                if u < u0 || u >= u1 || v < v0 || v >= v1 {
                    continue;
                }
                let ray = Ray::new(p.origin, p.to_local * dir_cam);
                // With the direction's camera z set to 1, the ray parameter is the z-depth.
                if let Some(hit) = p.part.shape.cast_local_ray_and_get_normal(&ray, best, true) {
                    if hit.time_of_impact < best && hit.time_of_impact > 0.0 {
                        best = hit.time_of_impact;
                        let n = p.rotation * hit.normal;
                        lit = Some((j, n, n.dot(&light).max(0.0)));
                    }
                }
            }
            let colour = match lit {
                None => BACKGROUND,
                Some((j, n, mut lambert)) => {
                    if lambert > 0.0 {
                        let point = cam_origin + cam_rot * (dir_cam * best) + n * SHADOW_BIAS;
                        if in_shadow(&prepared, j, point, light) {
                            lambert = 0.0;
                        }
                    }
                    let shade = AMBIENT + (1.0 - AMBIENT) * lambert;
                    prepared[j].part.colour.map(|c| c * shade)
                }
            };
            let i = v * w + u;
            if best.is_finite() {
                depth[i] = best;
            }
            for c in 0..3 {
                rgb[i * 3 + c] = (colour[c].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    Frame {
        width: w,
        height: h,
        rgb,
        depth,
    }
}

/// How far off a surface, along its normal, its shadow ray starts, so that the surface does not
/// shadow itself through rounding.
const SHADOW_BIAS: f32 = 1e-4;

/// Whether a part other than `own` lies between `point` and the light.
fn in_shadow(prepared: &[Prepared], own: usize, point: Point3<f32>, light: Vector3<f32>) -> bool {
    let ray = Ray::new(point, light);
    prepared.iter().enumerate().any(|(j, p)| {
        j != own
            && p.world_aabb.intersects_local_ray(&ray, f32::MAX)
            && p.part.shape.intersects_ray(&p.pose, &ray, f32::MAX)
    })
}

/// The pixel rectangle a part's bounding sphere can cover; the whole image when the sphere
/// reaches behind the camera.
fn screen_bounds(camera: &PinholeCamera, part: &Part, pose: &Isometry3<f32>) -> [usize; 4] {
    let full = [0, camera.width, 0, camera.height];
    let local_aabb = part.shape.compute_local_aabb();
    let centre = pose * local_aabb.center();
    let radius = local_aabb.half_extents().norm();
    let c = camera.cam_to_base.inverse_transform_point(&centre);
    if c.z - radius <= 0.01 {
        return full;
    }
    let k = camera.intrinsics;
    // A sphere of radius r at depth z projects inside a disc of radius f * r / (z - r) around
    // the projection of its centre (a conservative bound).
    let ru = k.fx * radius / (c.z - radius) + 1.0;
    let rv = k.fy * radius / (c.z - radius) + 1.0;
    let u = k.fx * c.x / c.z + k.cx;
    let v = k.fy * c.y / c.z + k.cy;
    let clamp = |x: f32, max: usize| x.floor().clamp(0.0, max as f32) as usize;
    [
        clamp(u - ru, camera.width),
        clamp(u + ru + 1.0, camera.width),
        clamp(v - rv, camera.height),
        clamp(v + rv + 1.0, camera.height),
    ]
}

/// RealSense-like depth noise: Gaussian error growing with the square of the distance, holes
/// at depth discontinuities and a few random dropouts, then millimetre quantisation.
pub fn add_depth_noise(frame: &mut Frame, seed: u64) {
    let mut rng = StdRng::seed_from_u64(seed);
    let unit = Normal::new(0.0f32, 1.0).expect("unit normal");
    let (w, h) = (frame.width, frame.height);
    let clean = frame.depth.clone();
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let z = clean[i];
            if z <= 0.0 {
                continue;
            }
            let edge = [(1i32, 0i32), (0, 1), (-1, 0), (0, -1)]
                .iter()
                .any(|(du, dv)| {
                    let (nu, nv) = (u as i32 + du, v as i32 + dv);
                    nu >= 0
                        && nv >= 0
                        && (nu as usize) < w
                        && (nv as usize) < h
                        && (clean[nv as usize * w + nu as usize] - z).abs() > 0.03
                });
            if (edge && rng.random_bool(0.5)) || rng.random_bool(0.01) {
                frame.depth[i] = 0.0;
                continue;
            }
            let sigma = 0.001 + 0.0025 * z * z;
            let noisy = z + sigma * unit.sample(&mut rng);
            frame.depth[i] = (noisy * 1000.0).round() / 1000.0;
        }
    }
}
