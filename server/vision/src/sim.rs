//! The simulated cell: a true world (true intrinsics, camera mounting and tag placement) apart
//! from the nominal values the pipeline is told, and a renderer of what a webcam would see.
//!
//! The renderer traces 4 x 4 rays per pixel through the true distortion model onto the tag's
//! plane (anti-aliasing), draws AprilTag's own pattern for the tag on a white card, the card's
//! back in grey when it faces away, a fixed cluttered background, then applies exposure, a
//! Gaussian blur and Gaussian pixel noise, and quantises to 8 bits. Nothing outside this module
//! reads the truth, except `vlink simulate` writing it to `truth.json` for the benchmarks.

use crate::error::VisionError;
use crate::image::GrayImage;
use crate::tag::{pattern, TagPattern};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use vlink_engine::camera::{tag_faces_camera, Intrinsics};
use vlink_engine::handeye::HandEye;
use vlink_engine::rng::SplitMix64;
use vlink_engine::robot::Joints;
use vlink_engine::Robot;

/// Settings of the simulated cell; defaults follow the paper's setup.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Seed of every random choice (mounting errors, background, noise).
    pub seed: u64,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Nominal focal length, px.
    pub focal_px: f64,
    /// Pixel noise, grey levels (standard deviation).
    pub noise_sigma: f64,
    /// Blur, px (standard deviation).
    pub blur_sigma: f64,
    /// Exposure gain on the scene.
    pub exposure: f64,
    /// Frames per second.
    pub fps: f64,
    /// Healthy encoders' noise, rad (standard deviation).
    pub encoder_noise_rad: f64,
    /// Side of the tag's black square, m.
    pub tag_size_m: f64,
    /// Tag family.
    pub family: String,
    /// Tag id.
    pub tag_id: u32,
    /// A tag cube: four more tags (ids `tag_id + 1 ..`) on the sides around the first one.
    pub cube: bool,
    /// Where the camera stands and where the tag is mounted.
    pub layout: Layout,
}

/// The cell's layout: where the camera stands (its nominal place; the true one is off by a
/// stand's errors) and where the tag is mounted on the hand (nominally; the true mount is off by
/// a hand's errors).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Layout {
    /// The camera faces the tag at the arm's home from 0.6 m, turned 25 deg about the vertical
    /// from the tag's normal; the tag on the back of the hand (engine's
    /// `default_tool_from_tag`). For any arm. With the Jaco2 at the paper's pick A and place B the
    /// tool points down and the tag faces the ceiling: the camera does not see the grip and
    /// release.
    #[default]
    Behind,
    /// The Jaco2 only: the camera on a stand in front of the arm, on the side of the pick and
    /// place points, at (-0.05, -0.95, 0.35) m looking at (0, -0.25, 0.31) m; the tag on the side
    /// of the hand (engine's `side_tool_from_tag`). It sees the tag at home and at A and B, 0.6 to
    /// 0.75 m away, so the grip and release are verified by the camera; some faults turn the tag
    /// out of its view (joint 4 at 200 deg, joint 3 at 70 deg), where a look motion helps.
    Front,
}

impl Layout {
    /// The layout named `name` ("behind" or "front").
    pub fn parse(name: &str) -> Result<Self, String> {
        match name {
            "behind" => Ok(Self::Behind),
            "front" => Ok(Self::Front),
            other => Err(format!(
                "unknown simulated cell layout {other:?}: \"behind\" or \"front\""
            )),
        }
    }

    /// Its name.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Behind => "behind",
            Self::Front => "front",
        }
    }

    /// The tag's nominal mounting on the tool.
    pub fn tool_from_tag(&self) -> Isometry3<f64> {
        match self {
            Self::Behind => vlink_engine::calibration_run::default_tool_from_tag(),
            Self::Front => vlink_engine::calibration_run::side_tool_from_tag(),
        }
    }

    /// The camera's nominal `base_from_camera` for `robot`.
    fn base_from_camera(&self, robot: &Robot) -> Isometry3<f64> {
        match self {
            Self::Behind => {
                let reference = robot.fk(&robot.home) * self.tool_from_tag();
                let centre = reference.translation.vector;
                let outward = reference.rotation * -Vector3::z();
                let eye_dir =
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 25f64.to_radians())
                        * outward;
                look_at(&(centre + eye_dir * 0.6), &centre)
            }
            Self::Front => look_at(
                &Vector3::new(-0.05, -0.95, 0.35),
                &Vector3::new(0.0, -0.25, 0.31),
            ),
        }
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            width: 640,
            height: 480,
            focal_px: 600.0,
            noise_sigma: 2.0,
            blur_sigma: 0.6,
            exposure: 1.0,
            fps: 30.0,
            encoder_noise_rad: 0.01f64.to_radians(),
            tag_size_m: 0.03,
            family: "tag36h11".into(),
            tag_id: 0,
            cube: false,
            layout: Layout::Behind,
        }
    }
}

/// What a part of the cell really is, or what the pipeline is told it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellModel {
    /// Camera intrinsics.
    pub intrinsics: Intrinsics,
    /// Camera and tag mounting.
    pub hand_eye: HandEye,
}

/// The simulated cell.
pub struct SimCell {
    /// The arm.
    pub robot: Robot,
    /// Its settings.
    pub config: SimConfig,
    truth: CellModel,
    /// What the pipeline is told: the nominal intrinsics and mounting (off by realistic errors).
    pub nominal: CellModel,
    patterns: Vec<TagPattern>,
    layout: Vec<Isometry3<f64>>,
    background: GrayImage,
    rays: Vec<[f64; 2]>,
}

fn perturb(t: &Isometry3<f64>, rng: &mut SplitMix64, metres: f64, radians: f64) -> Isometry3<f64> {
    let dt = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * (metres / 3f64.sqrt());
    let dr = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * (radians / 3f64.sqrt());
    Isometry3::from_parts(Translation3::from(dt), UnitQuaternion::from_scaled_axis(dr)) * t
}

/// A tag cube around the first tag: a cube of side 1.6 tag sizes behind it, its four sides
/// carrying tags 1 to 4 (`tag0_from_tag`, each tag's z into the cube).
pub fn cube_layout(tag_size_m: f64) -> Vec<Isometry3<f64>> {
    let half = 0.8 * tag_size_m;
    let centre = Translation3::new(0.0, 0.0, half);
    [
        (Vector3::y_axis(), 0.5),
        (Vector3::y_axis(), -0.5),
        (Vector3::x_axis(), 0.5),
        (Vector3::x_axis(), -0.5),
    ]
    .iter()
    .map(|(axis, turns)| {
        Isometry3::from_parts(
            centre,
            UnitQuaternion::from_axis_angle(axis, turns * std::f64::consts::PI),
        ) * Isometry3::from_parts(centre.inverse(), UnitQuaternion::identity())
    })
    .collect()
}

/// The camera pose that looks at `target` from `eye` with its x axis level (OpenCV frame).
pub fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let mut x = z.cross(&Vector3::z());
    if x.norm() < 1e-6 {
        x = Vector3::x();
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_basis_unchecked(&[x, y, z]);
    Isometry3::from_parts(
        Translation3::from(*eye),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

impl SimCell {
    /// Builds the cell: nominal mounting from the reference pose (the arm's home), the truth off
    /// by 10 mm and 2 deg (camera stand), 3 mm and 2 deg (tag), 0.4 % focal, 2.5 px principal
    /// point and some distortion.
    pub fn new(robot: Robot, config: SimConfig) -> Result<Self, VisionError> {
        if config.layout == Layout::Front && robot.name != vlink_engine::arms::jaco2().name {
            return Err(VisionError::Camera(format!(
                "the simulated cell's front layout is the Jaco2's; {} has only \"behind\"",
                robot.name
            )));
        }
        let mut rng = SplitMix64::new(config.seed ^ 0x51_u64);
        let layout = if config.cube {
            cube_layout(config.tag_size_m)
        } else {
            Vec::new()
        };
        let patterns = (0..=layout.len() as u32)
            .map(|i| pattern(&config.family, config.tag_id + i))
            .collect::<Result<Vec<_>, _>>()?;
        let (w, h) = (config.width, config.height);
        let nominal_k = Intrinsics {
            width: w,
            height: h,
            fx: config.focal_px,
            fy: config.focal_px,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            dist: [-0.04, 0.06, 0.0, 0.0, 0.0],
        };
        let true_k = Intrinsics {
            fx: nominal_k.fx * (1.0 + 0.004 * rng.normal().clamp(-2.0, 2.0)),
            fy: nominal_k.fy * (1.0 + 0.004 * rng.normal().clamp(-2.0, 2.0)),
            cx: nominal_k.cx + 2.5 * rng.normal().clamp(-2.0, 2.0),
            cy: nominal_k.cy + 2.5 * rng.normal().clamp(-2.0, 2.0),
            dist: [-0.045, 0.07, 0.0004, -0.0003, 0.0],
            ..nominal_k
        };
        let nominal_tag = config.layout.tool_from_tag();
        let nominal_camera = config.layout.base_from_camera(&robot);
        let nominal = CellModel {
            intrinsics: nominal_k,
            hand_eye: HandEye {
                base_from_camera: nominal_camera,
                tool_from_tag: nominal_tag,
            },
        };
        let truth = CellModel {
            intrinsics: true_k,
            hand_eye: HandEye {
                base_from_camera: perturb(&nominal_camera, &mut rng, 0.010, 2f64.to_radians()),
                tool_from_tag: nominal_tag
                    * perturb(&Isometry3::identity(), &mut rng, 0.003, 2f64.to_radians()),
            },
        };
        let background = clutter(
            w as usize,
            h as usize,
            &mut SplitMix64::new(config.seed ^ 0xB6),
        );
        let rays = (0..h as usize)
            .flat_map(|y| (0..w as usize).map(move |x| (x, y)))
            .map(|(x, y)| {
                let (a, b) = true_k.undistort(
                    (x as f64 - true_k.cx) / true_k.fx,
                    (y as f64 - true_k.cy) / true_k.fy,
                );
                [a, b]
            })
            .collect();
        Ok(Self {
            robot,
            config,
            truth,
            nominal,
            patterns,
            layout,
            background,
            rays,
        })
    }

    /// The tag cube's layout (`tag0_from_tag` of tags 1, 2, ...), empty for one tag. A cube is
    /// made precisely: its layout is known, only its mounting is not.
    pub fn layout(&self) -> &[Isometry3<f64>] {
        &self.layout
    }

    /// The ids of the cube's further tags.
    pub fn cube_ids(&self) -> Vec<u32> {
        (1..=self.layout.len() as u32)
            .map(|i| self.config.tag_id + i)
            .collect()
    }

    /// The true cell. Only the simulator and `truth.json` may use it.
    pub fn truth(&self) -> &CellModel {
        &self.truth
    }

    /// The tag's true pose in the camera for true joints `q`.
    pub fn true_camera_from_tag(&self, q: &Joints) -> Isometry3<f64> {
        self.truth.hand_eye.camera_from_tag(&self.robot, q)
    }

    /// What the encoders report for true joints `q`: noise on each, except `dead` joints which
    /// read the given values whatever the joint does.
    pub fn readings(&self, q: &Joints, dead: &[(usize, f64)], rng: &mut SplitMix64) -> Joints {
        let mut r: Joints =
            std::array::from_fn(|i| q[i] + self.config.encoder_noise_rad * rng.normal());
        for &(j, v) in dead {
            r[j] = v;
        }
        r
    }

    fn ray_at(&self, x: f64, y: f64) -> [f64; 2] {
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        let xf = x.clamp(0.0, (w - 1) as f64);
        let yf = y.clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (xf.floor() as usize, yf.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (xf - x0 as f64, yf - y0 as f64);
        let at = |xx: usize, yy: usize| self.rays[yy * w + xx];
        let (a, b, c, d) = (at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1));
        let lerp = |k: usize| {
            (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
        };
        // Extrapolate linearly outside the grid (pixels at the very edge).
        let ex = x - xf;
        let ey = y - yf;
        [
            lerp(0) + ex / self.truth.intrinsics.fx,
            lerp(1) + ey / self.truth.intrinsics.fy,
        ]
    }

    /// Renders the camera's view for true joints `q`, with fresh noise from `rng`.
    pub fn render(&self, q: &Joints, rng: &mut SplitMix64) -> GrayImage {
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        let mut scene: Vec<f64> = self.background.data.iter().map(|&v| v as f64).collect();
        let ct0 = self.true_camera_from_tag(q);
        // Cards facing away first, so that faces towards the camera cover them (a convex cube's
        // front faces never overlap one another).
        let cards: Vec<(Isometry3<f64>, &TagPattern)> = self
            .patterns
            .iter()
            .enumerate()
            .map(|(i, pattern)| {
                (
                    if i == 0 {
                        ct0
                    } else {
                        ct0 * self.layout[i - 1]
                    },
                    pattern,
                )
            })
            .collect();
        for front in [false, true] {
            for (ct, pattern) in cards
                .iter()
                .filter(|(ct, _)| tag_faces_camera(ct, 0.0) == front)
            {
                self.draw_tag(&mut scene, ct, pattern);
            }
        }
        for v in scene.iter_mut() {
            *v *= self.config.exposure;
        }
        let blurred = gaussian_blur(&scene, w, h, self.config.blur_sigma);
        let data = blurred
            .iter()
            .map(|&v| {
                (v + self.config.noise_sigma * rng.normal())
                    .round()
                    .clamp(0.0, 255.0) as u8
            })
            .collect();
        GrayImage {
            width: w,
            height: h,
            data,
        }
    }

    fn draw_tag(&self, scene: &mut [f64], ct: &Isometry3<f64>, pattern: &TagPattern) {
        let (w, h) = (self.config.width as usize, self.config.height as usize);
        let k = &self.truth.intrinsics;
        let cell = self.config.tag_size_m / pattern.black_cells as f64;
        let half_pattern = pattern.size as f64 / 2.0;
        let half_card = cell * (pattern.size as f64 / 2.0 + 1.0);
        let faces = tag_faces_camera(ct, 0.0);
        // Bounding box of the card in the image.
        let corners = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]
            .map(|[a, b]| ct * nalgebra::Point3::new(a * half_card, b * half_card, 0.0));
        let projected: Vec<_> = corners
            .iter()
            .filter_map(|p| k.project(&p.coords))
            .collect();
        if projected.len() == 4 {
            let x0 = projected
                .iter()
                .map(|p| p.x)
                .fold(f64::INFINITY, f64::min)
                .floor()
                .max(0.0) as usize;
            let x1 = (projected
                .iter()
                .map(|p| p.x)
                .fold(f64::NEG_INFINITY, f64::max)
                .ceil()
                + 1.0)
                .min(w as f64)
                .max(0.0) as usize;
            let y0 = projected
                .iter()
                .map(|p| p.y)
                .fold(f64::INFINITY, f64::min)
                .floor()
                .max(0.0) as usize;
            let y1 = (projected
                .iter()
                .map(|p| p.y)
                .fold(f64::NEG_INFINITY, f64::max)
                .ceil()
                + 1.0)
                .min(h as f64)
                .max(0.0) as usize;
            let r = ct.rotation.to_rotation_matrix();
            let normal = r * Vector3::z();
            let origin = ct.translation.vector;
            let r_t = r.transpose();
            let (black, white, back) = (30.0, 220.0, 70.0);
            const N: usize = 4;
            for y in y0..y1 {
                for x in x0..x1 {
                    let mut sum = 0.0;
                    let mut hits = 0;
                    for sy in 0..N {
                        for sx in 0..N {
                            let u = x as f64 + (sx as f64 + 0.5) / N as f64 - 0.5;
                            let v = y as f64 + (sy as f64 + 0.5) / N as f64 - 0.5;
                            let [rx, ry] = self.ray_at(u, v);
                            let ray = Vector3::new(rx, ry, 1.0);
                            let denom = normal.dot(&ray);
                            if denom.abs() < 1e-12 {
                                continue;
                            }
                            let s = normal.dot(&origin) / denom;
                            if s <= 0.0 {
                                continue;
                            }
                            let p = r_t * (ray * s - origin);
                            if p.x.abs() > half_card || p.y.abs() > half_card {
                                continue;
                            }
                            hits += 1;
                            sum += if !faces {
                                back
                            } else {
                                let col = p.x / cell + half_pattern;
                                let row = p.y / cell + half_pattern;
                                if col >= 0.0
                                    && row >= 0.0
                                    && (col as usize) < pattern.size
                                    && (row as usize) < pattern.size
                                {
                                    if pattern.cells[row as usize * pattern.size + col as usize]
                                        > 127
                                    {
                                        white
                                    } else {
                                        black
                                    }
                                } else {
                                    white
                                }
                            };
                        }
                    }
                    if hits > 0 {
                        let bg = scene[y * w + x];
                        let frac = hits as f64 / (N * N) as f64;
                        scene[y * w + x] = sum / hits as f64 * frac + bg * (1.0 - frac);
                    }
                }
            }
        }
    }

    /// Whether the tag is truly in the picture for true joints `q` (facing the camera, every
    /// corner inside the image). For the simulator's own bookkeeping only.
    pub fn truly_visible(&self, q: &Joints) -> bool {
        let ct = self.true_camera_from_tag(q);
        tag_faces_camera(&ct, 0.2)
            && vlink_engine::camera::project_tag(
                &self.truth.intrinsics,
                &ct,
                self.config.tag_size_m,
            )
            .is_some_and(|px| px.iter().all(|p| self.truth.intrinsics.contains(p, 2.0)))
    }
}

fn gaussian_blur(src: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    if sigma <= 0.0 {
        return src.to_vec();
    }
    let radius = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f64> = (-radius..=radius)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / total).collect();
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let xx = (x as isize + i as isize - radius).clamp(0, w as isize - 1) as usize;
                s += k * src[y * w + xx];
            }
            tmp[y * w + x] = s;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let yy = (y as isize + i as isize - radius).clamp(0, h as isize - 1) as usize;
                s += k * tmp[yy * w + x];
            }
            out[y * w + x] = s;
        }
    }
    out
}

/// A fixed cluttered background: a lit gradient with overlapping boxes and bars of varied grey.
fn clutter(w: usize, h: usize, rng: &mut SplitMix64) -> GrayImage {
    let mut img = vec![0.0f64; w * h];
    for y in 0..h {
        for x in 0..w {
            img[y * w + x] = 90.0 + 50.0 * (x as f64 / w as f64) - 30.0 * (y as f64 / h as f64);
        }
    }
    for _ in 0..60 {
        let bw = rng.range(10.0, w as f64 / 3.0) as usize;
        let bh = rng.range(10.0, h as f64 / 3.0) as usize;
        let x0 = rng.range(0.0, w as f64) as usize;
        let y0 = rng.range(0.0, h as f64) as usize;
        let v = rng.range(20.0, 235.0);
        let slope = rng.range(-0.3, 0.3);
        for y in y0..(y0 + bh).min(h) {
            for x in x0..(x0 + bw).min(w) {
                img[y * w + x] = (v + slope * (x - x0) as f64).clamp(0.0, 255.0);
            }
        }
    }
    GrayImage {
        width: w,
        height: h,
        data: img.iter().map(|v| v.round() as u8).collect(),
    }
}
