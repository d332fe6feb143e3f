//! The fast illumination (short characteristics swept from the star) against the
//! exact traversal, and its OpenCL kernels against their CPU mirror.

mod common;

use common::{assert_physical, opencl, random_volume};
use glam::DVec3;
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::model::volume::Volume;
use nebula3d::render::cases::illumination_cases;
use nebula3d::render::cpu::{CpuBackend, tau_field};
use nebula3d::render::{Backend, Illumination, Plan, Precision, relative_l2};

fn field_l2(a: &[f64], b: &[f64]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        num += (x - y) * (x - y);
        den += y * y;
    }
    if den == 0.0 {
        num.sqrt()
    } else {
        (num / den).sqrt()
    }
}

fn render(
    b: &mut dyn Backend,
    ill: Illumination,
    scene: &Scene,
    view: ViewSpec,
) -> nebula3d::render::Image {
    b.set_illumination(ill);
    let cam = Camera::new(view, scene.volume, None, None).unwrap();
    b.render(scene, &cam).unwrap()
}

/// Bound on the front view, fast against exact, on every bench volume at 32³
/// (measured: 0.25% to 1.5%, the opaque slab's sharp shadow 2.8%; docs/BENCHMARKS.md
/// has the errors at 64³ and up, which fall with n).
const FAST_VS_EXACT_FRONT: f64 = 0.04;
/// Bound on the attenuation exp(-tau_star), relative L2 over the volume at 32³
/// (measured: 1.2% to 7.5%; interpolation blurs the slab's shadow edge, 14.5%, and
/// the thin shell's grazing rays, 28.5%, most).
const FAST_VS_EXACT_ATTENUATION: f64 = 0.4;
/// The OpenCL sweep (float32) against its CPU mirror (float64).
const OPENCL_VS_CPU_FAST: f64 = 1e-5;

#[test]
fn fast_is_close_to_exact_on_the_bench_volumes() {
    let n = 32;
    let mut cpu = CpuBackend::new();
    for case in illumination_cases(n).unwrap() {
        let scene = Scene::new(&case.volume, case.dust, &case.stars).unwrap();
        let exact = render(&mut cpu, Illumination::Exact, &scene, ViewSpec::Front);
        let fast = render(&mut cpu, Illumination::Fast, &scene, ViewSpec::Front);
        let e = relative_l2(&fast, &exact);
        let cam = Camera::new(ViewSpec::Front, &case.volume, None, None).unwrap();
        let plan = Plan::new(&scene, &cam, true);
        let s = case.volume.to_grid(case.stars[0].position);
        let d = &case.volume.density;
        let te = tau_field(&plan.clone().with_illumination(Illumination::Exact), d, s);
        let tf = tau_field(&plan.clone().with_illumination(Illumination::Fast), d, s);
        let att = |t: &[f64]| t.iter().map(|v| (-v).exp()).collect::<Vec<f64>>();
        let ea = field_l2(&att(&tf), &att(&te));
        eprintln!(
            "{}: front rel L2 {e:.2e}, tau rel L2 {:.2e}, exp(-tau) rel L2 {ea:.2e}",
            case.name,
            field_l2(&tf, &te)
        );
        assert!(
            e < FAST_VS_EXACT_FRONT,
            "{}: front view rel L2 {e}",
            case.name
        );
        assert!(
            ea < FAST_VS_EXACT_ATTENUATION,
            "{}: exp(-tau) rel L2 {ea}",
            case.name
        );
    }
}

#[test]
fn opencl_fast_matches_its_cpu_mirror() {
    let Some(mut gpu) = opencl(Precision::F32) else {
        return;
    };
    let mut cpu = CpuBackend::new();
    let dust = Dust::new(0.6, 0.6, 1.0).unwrap();
    let mut worst = 0.0f64;
    let stars_for = |v: &Volume| {
        let e = v.extent();
        vec![
            vec![Star::new(DVec3::ZERO, 1.0).unwrap()],
            vec![Star::new(DVec3::new(0.21 * e.x, -0.33 * e.y, 0.07 * e.z), 2.0).unwrap()],
            vec![Star::new(DVec3::new(0.8 * e.x, 0.1 * e.y, -0.6 * e.z), 1.0).unwrap()],
            vec![
                Star::new(DVec3::new(0.1 * e.x, 0.0, 0.0), 1.0).unwrap(),
                Star::new(DVec3::new(-0.3 * e.x, 0.2 * e.y, 0.3 * e.z), 0.5).unwrap(),
            ],
        ]
    };
    for (k, &(nx, ny, nz)) in [(24, 24, 24), (17, 30, 13), (40, 9, 21)].iter().enumerate() {
        let vol = random_volume(nx, ny, nz, 300 + k as u64, 0.5);
        for stars in stars_for(&vol) {
            let scene = Scene::new(&vol, dust, &stars).unwrap();
            for view in [ViewSpec::Front, ViewSpec::AzEl(37.0, -21.0)] {
                let a = render(&mut gpu, Illumination::Fast, &scene, view);
                let b = render(&mut cpu, Illumination::Fast, &scene, view);
                let e = relative_l2(&a, &b);
                assert!(b.max() > 0.0);
                assert!(
                    e < OPENCL_VS_CPU_FAST,
                    "{nx}x{ny}x{nz} {stars:?} {view}: rel L2 {e:e}"
                );
                worst = worst.max(e);
            }
        }
    }
    eprintln!("worst relative L2, fast OpenCL f32 vs fast CPU f64: {worst:e}");
}

#[test]
fn fast_handles_the_extremes() {
    let mut backends: Vec<Box<dyn Backend>> = vec![Box::new(CpuBackend::new())];
    if let Some(gpu) = opencl(Precision::F32) {
        backends.push(Box::new(gpu));
    }
    let n = 21; // odd: the centre of the box is the centre of a voxel
    let h = 1.0 / n as f64;
    for (name, tau_total, star) in [
        ("tau 0", 0.0, DVec3::ZERO),
        ("tau 1e-6", 1e-6, DVec3::ZERO),
        ("tau 1e4", 1e4, DVec3::ZERO),
        (
            "star inside a voxel off-centre",
            3.0,
            DVec3::new(0.3 * h, -0.2 * h, 0.1 * h),
        ),
        (
            "star on a voxel corner",
            3.0,
            DVec3::new(0.5 * h, 0.5 * h, -0.5 * h),
        ),
        ("star far outside", 1.0, DVec3::new(40.0, -3.0, 9.0)),
    ] {
        let rho = (tau_total / (n as f64 * h)) as f32;
        let vol = Volume::from_density(n, n, n, h, vec![rho; n * n * n]).unwrap();
        let stars = [Star::new(star, 1.0).unwrap()];
        let scene = Scene::new(&vol, Dust::default(), &stars).unwrap();
        let exact = render(
            &mut CpuBackend::new(),
            Illumination::Exact,
            &scene,
            ViewSpec::Front,
        );
        for b in backends.iter_mut() {
            let img = render(b.as_mut(), Illumination::Fast, &scene, ViewSpec::Front);
            let what = format!("{name} {}", b.describe());
            assert_physical(&img, &what);
            let e = relative_l2(&img, &exact);
            eprintln!("{what}: rel L2 vs exact {e:.2e}");
            if tau_total > 0.0 && tau_total < 100.0 {
                assert!(img.max() > 0.0, "{what}: all black");
                assert!(e < 0.01, "{what}: rel L2 vs exact {e}");
            }
        }
    }
    // Density 0: no extinction, fast and exact are the same image.
    let vol = Volume::from_density(8, 8, 8, 0.125, vec![0.0; 512]).unwrap();
    let stars = [Star::new(DVec3::ZERO, 1.0).unwrap()];
    let scene = Scene::new(&vol, Dust::default(), &stars).unwrap();
    let a = render(
        &mut CpuBackend::new(),
        Illumination::Fast,
        &scene,
        ViewSpec::Front,
    );
    let b = render(
        &mut CpuBackend::new(),
        Illumination::Exact,
        &scene,
        ViewSpec::Front,
    );
    assert_eq!(a, b);
}

#[test]
fn the_choice_parses_resolves_and_says_what_it_picked() {
    for (s, m) in [
        ("exact", Illumination::Exact),
        ("fast", Illumination::Fast),
        ("auto", Illumination::Auto),
    ] {
        assert_eq!(s.parse::<Illumination>().unwrap(), m);
        assert_eq!(m.to_string(), s);
        assert_eq!(serde_json::to_string(&m).unwrap(), format!("\"{s}\""));
        assert_eq!(
            serde_json::from_str::<Illumination>(&format!("\"{s}\"")).unwrap(),
            m
        );
    }
    assert!("quick".parse::<Illumination>().is_err());
    assert_eq!(Illumination::Auto.resolve(32, 32, 32), Illumination::Exact);
    assert_eq!(Illumination::Auto.resolve(64, 64, 64), Illumination::Fast);
    assert_eq!(
        Illumination::Exact.resolve(256, 256, 256),
        Illumination::Exact
    );
    let d = Illumination::Auto.describe(128, 128, 128);
    assert!(d.starts_with("auto → fast"), "{d}");
    assert!(
        Illumination::Auto
            .describe(16, 16, 16)
            .starts_with("auto → exact")
    );
    // The plan carries the resolved choice into the build options.
    let vol = random_volume(8, 8, 8, 1, 0.5);
    let stars = [Star::new(DVec3::ZERO, 1.0).unwrap()];
    let scene = Scene::new(&vol, Dust::default(), &stars).unwrap();
    let cam = Camera::new(ViewSpec::Front, &vol, None, None).unwrap();
    let plan = Plan::new(&scene, &cam, false);
    assert_eq!(plan.spec.illumination, Illumination::Exact);
    assert!(plan.spec.build_options().contains("-DFAST_ILLUMINATION=0"));
    let fast = plan.with_illumination(Illumination::Fast);
    assert!(fast.spec.build_options().contains("-DFAST_ILLUMINATION=1"));
    assert!(nebula3d::render::memory_estimate(&fast, true) > 4 * 512);
}

/// `auto` takes fast only where its error stays below `AUTO_FAST_TOLERANCE` (issue 25):
/// the dense core at 64³, whose fast view is several 1e-3 off, gets exact; the same
/// smooth cloud at a fiftieth of its optical depth gets fast, and is within the
/// tolerance; the estimate is near the measured error; both backends choose alike.
#[test]
fn auto_takes_fast_only_where_its_error_stays_below_the_tolerance() {
    use nebula3d::render::auto::{self, AUTO_FAST_TOLERANCE};
    let n = 64;
    let cases = illumination_cases(n).unwrap();
    let pick = |name: &str| cases.iter().find(|c| c.name == name).unwrap();
    let mut cpu = CpuBackend::new();
    let core = pick("dense core, tau 50");
    let synth = pick("synth (mean tau 1)");
    let mut thin = synth.volume.clone();
    thin.density.iter_mut().for_each(|d| *d *= 0.02);
    let mut gpu = opencl(Precision::F32);
    for (what, vol, stars, want) in [
        ("dense core", &core.volume, &core.stars, Illumination::Exact),
        (
            "smooth cloud, tau 1",
            &synth.volume,
            &synth.stars,
            Illumination::Exact,
        ),
        (
            "smooth cloud, tau 0.02",
            &thin,
            &synth.stars,
            Illumination::Fast,
        ),
    ] {
        let scene = Scene::new(vol, Dust::default(), stars).unwrap();
        let cam = Camera::new(ViewSpec::Front, vol, None, None).unwrap();
        let c = auto::choose(&scene, &cam);
        let exact = render(&mut cpu, Illumination::Exact, &scene, ViewSpec::Front);
        let fast = render(&mut cpu, Illumination::Fast, &scene, ViewSpec::Front);
        let e = relative_l2(&fast, &exact);
        eprintln!(
            "{what}: fast vs exact {e:.2e}, estimate {:.2e} ({}), auto → {}",
            c.estimate, c.how, c.illumination
        );
        assert_eq!(c.illumination, want, "{what}: {c:?}, measured {e:e}");
        if want == Illumination::Exact {
            assert!(e > AUTO_FAST_TOLERANCE, "{what}: {e}");
            // Sampled lines of sight: within a factor 2 of the full renders.
            assert!(
                c.estimate > 0.5 * e && c.estimate < 2.0 * e,
                "{what}: {c:?} {e}"
            );
        } else {
            assert!(e < AUTO_FAST_TOLERANCE, "{what}: {e}");
        }
        // The renderer does what auto chose, on both backends.
        let a = render(&mut cpu, Illumination::Auto, &scene, ViewSpec::Front);
        assert_eq!(
            a,
            if want == Illumination::Fast {
                fast.clone()
            } else {
                exact.clone()
            }
        );
        if let Some(g) = gpu.as_mut() {
            let b = render(g, Illumination::Auto, &scene, ViewSpec::Front);
            let d = relative_l2(&b, &a);
            assert!(d < 1e-4, "{what}: OpenCL auto vs CPU auto {d:e}");
        }
    }
}
