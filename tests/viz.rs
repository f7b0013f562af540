//! The pictures (src/viz) on synthetic inputs, no engine: each picture's size; text really
//! rendered in the title, axis-label, legend, tile-label, colour-bar and caption regions (dark
//! pixels where only text is dark); the projected plan exactly where the geometry puts it in
//! every camera of the frame figure, and nothing in a camera that does not see it; the BEV
//! waypoints at their metre coordinates; the GIF's frame count; a missing `gt` left out of the
//! plot; the demo scene's synthetic `gt` consistent with its ego motion; the eval charts.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use serde_json::json;
use ssr_gpu::io::scene::{self, Scene};
use ssr_gpu::viz::{self, frame, BevLayout, CameraView, Caption, GtPlan, PlanView};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn demo_scene() -> Scene {
    Scene::load(&repo().join("assets/demo_scene")).unwrap()
}

/// Pixels in [x0, x1) × [y0, y1) with every channel below 100: text (black) and nothing else in
/// the regions tested.
fn dark(img: &RgbImage, x0: u32, y0: u32, x1: u32, y1: u32) -> usize {
    let mut n = 0;
    for y in y0..y1.min(img.height()) {
        for x in x0..x1.min(img.width()) {
            if img.get_pixel(x, y).0.iter().all(|&c| c < 100) {
                n += 1;
            }
        }
    }
    n
}

fn count_color(img: &RgbImage, c: [u8; 3]) -> usize {
    img.pixels().filter(|p| p.0 == c).count()
}

fn rgb(c: plotters::style::RGBColor) -> [u8; 3] {
    [c.0, c.1, c.2]
}

/// Modes [3][6][2]: right (x > 0), left (x < 0), straight, all forward.
fn modes() -> Vec<f32> {
    let mut t = vec![0f32; 36];
    for s in 0..6 {
        let k = (s + 1) as f32;
        let (x, y) = (1.5 * k, k);
        t[s * 2..s * 2 + 2].copy_from_slice(&[x, y]);
        t[12 + s * 2..12 + s * 2 + 2].copy_from_slice(&[-x, y]);
        t[24 + s * 2..24 + s * 2 + 2].copy_from_slice(&[0.0, 2.0 * k]);
    }
    t
}

fn gt_plan() -> GtPlan {
    GtPlan {
        positions: std::array::from_fn(|t| [-0.9, 1.8 * (t + 1) as f64]),
        masks: [true, true, true, true, true, false],
    }
}

/// One gaussian blob per token, token s peaking at (10 + 5 s, 20 + 4 s) with height 1 + s.
fn attention() -> Vec<f32> {
    let mut att = vec![0f32; 16 * 10000];
    for s in 0..16 {
        let (ci, cj) = (10.0 + 5.0 * s as f32, 20.0 + 4.0 * s as f32);
        for i in 0..100 {
            for j in 0..100 {
                let d2 = (i as f32 - ci).powi(2) + (j as f32 - cj).powi(2);
                att[s * 10000 + i * 100 + j] = (1.0 + s as f32) * (-d2 / 50.0).exp();
            }
        }
    }
    att
}

fn keep(name: &str, img: &RgbImage) {
    // SSR_GPU_TEST_PNG_DIR=DIR keeps the pictures to look at
    if let Ok(d) = std::env::var("SSR_GPU_TEST_PNG_DIR") {
        img.save(Path::new(&d).join(name)).unwrap();
    }
}

#[test]
fn bev_plot_has_its_size_axes_title_legend_and_waypoints_where_the_metres_are() {
    let traj = modes();
    let plan = PlanView { trajectories: &traj, selected: 2, command: "straight", gt: Some(gt_plan()) };
    let att = attention();
    let img = viz::bev_plot(&plan, Some(&viz::summed_attention(&att).unwrap())).unwrap();
    keep("bev.png", &img);
    assert_eq!(img.dimensions(), (viz::PLOT_W, viz::PLOT_H));
    let l: BevLayout = viz::BEV_LAYOUT;
    let (x0, y0, pw, ph) = l.plot_area(viz::PLOT_W, viz::PLOT_H);
    assert_eq!((pw, ph), (viz::bev::PLOT_AREA_W, viz::bev::PLOT_AREA_H));
    assert_eq!(l.extent(viz::PLOT_W, viz::PLOT_H), (16.0, 32.0), "12 px per metre on both axes");
    // text: title, y tick labels and description, x tick labels and description
    assert!(dark(&img, 0, 0, viz::PLOT_W, l.title_h) > 150, "title");
    assert!(dark(&img, 0, y0, l.y_label_w - 6, y0 + ph) > 150, "y-axis labels");
    // (below the tick marks)
    assert!(dark(&img, x0, y0 + ph + 7, x0 + pw, viz::PLOT_H) > 150, "x-axis labels");
    // the colour bar's labels, right of the bar itself
    let bar_x = viz::PLOT_W - l.colorbar_w;
    assert!(dark(&img, bar_x + 26, y0, viz::PLOT_W, y0 + ph) > 100, "colour-bar labels");
    // the selected mode's waypoints at their metre coordinates (12 px / m, y up)
    let to_px = |x: f32, y: f32| (x0 as f64 + (x as f64 + 16.0) * 12.0, y0 as f64 + (32.0 - y as f64) * 12.0);
    for s in 0..6 {
        let (u, v) = to_px(traj[24 + s * 2], traj[24 + s * 2 + 1]);
        assert_eq!(img.get_pixel(u.round() as u32, v.round() as u32).0, rgb(viz::SELECTED), "waypoint {s}");
    }
    // the unselected modes in their colours, the ground truth in its own
    for m in 0..2 {
        let (u, v) = to_px(traj[m * 12 + 10], traj[m * 12 + 11]);
        assert_eq!(img.get_pixel(u.round() as u32, v.round() as u32).0, rgb(viz::MODE_COLORS[m]), "mode {m} end");
    }
    assert!(count_color(&img, rgb(viz::GT_COLOR)) > 50);
    // bad lengths are errors, not panics
    assert!(viz::bev_plot(&PlanView { trajectories: &traj[..12], ..plan.clone() }, None).is_err());
    assert!(viz::bev_plot(&PlanView { selected: 3, ..plan.clone() }, None).is_err());
    assert!(viz::bev_plot(&plan, Some(&att[..100])).is_err());
}

#[test]
fn a_missing_gt_is_left_out_of_the_plot_and_its_legend() {
    let traj = modes();
    let with = PlanView { trajectories: &traj, selected: 0, command: "right", gt: Some(gt_plan()) };
    let without = PlanView { gt: None, ..with.clone() };
    let a = viz::bev_plot(&with, None).unwrap();
    let b = viz::bev_plot(&without, None).unwrap();
    keep("bev_no_gt.png", &b);
    assert_eq!(b.dimensions(), (viz::PLOT_W, viz::PLOT_H));
    let (x0, y0, _, _) = viz::BEV_LAYOUT.plot_area(viz::PLOT_W, viz::PLOT_H);
    // the legend (upper left of the plot area): 3 names without, a 4th with the ground truth
    let legend = |img: &RgbImage| dark(img, x0 + 4, y0 + 4, x0 + 190, y0 + 110);
    let (la, lb) = (legend(&a), legend(&b));
    assert!(lb > 150, "the three mode names are written: {lb} dark pixels");
    assert!(la > lb + 40, "'ground truth' adds a legend line: {la} vs {lb}");
    assert!(count_color(&a, rgb(viz::GT_COLOR)) > 50);
    assert_eq!(count_color(&b, rgb(viz::GT_COLOR)), 0, "no ground truth drawn");
    // from a scene frame: absent or unreadable `gt` gives no ground truth, not an error
    assert_eq!(GtPlan::from_scene_gt(None), None);
    assert_eq!(GtPlan::from_scene_gt(Some(&json!({"x": 1}))), None);
    let demo = demo_scene();
    let g = GtPlan::from_scene_gt(demo.frames[0].gt.as_ref()).expect("the demo scene carries gt");
    assert_eq!(g.masks, [true; 6]);
}

#[test]
fn attention_picture_labels_every_tile_on_one_colour_scale_with_forward_up() {
    let att = attention();
    let a = viz::attention_grid(&att).unwrap();
    keep("attention.png", &a);
    assert_eq!(a.dimensions(), (viz::ATT_W, viz::ATT_H));
    for s in 0..16 {
        let (ox, oy) = viz::tile_origin(s);
        let n = dark(&a, ox, oy - viz::attention::ATT_LABEL_H, ox + viz::ATT_TILE_W, oy);
        assert!(n > 60, "token {s}: label written ({n} dark pixels)");
        // the ego cross at the centre
        assert_eq!(a.get_pixel(ox + viz::ATT_TILE_W / 2, oy + viz::ATT_TILE_H / 2).0, [255, 255, 255]);
    }
    let bar_x = viz::ATT_W - viz::attention::ATT_BAR_W;
    assert!(dark(&a, bar_x + 26, 0, viz::ATT_W, viz::ATT_H) > 100, "colour-bar labels");
    // one scale: token 15 (height 16) reaches the top colour, token 0 (height 1) stays dark
    let brightest = |s: usize| {
        let (ox, oy) = viz::tile_origin(s);
        (0..viz::ATT_TILE_H)
            .flat_map(|y| (0..viz::ATT_TILE_W).map(move |x| (x, y)))
            .map(|(x, y)| a.get_pixel(ox + x, oy + y).0.iter().map(|&c| c as u32).sum::<u32>())
            .filter(|&v| v != 765) // the white ego cross
            .max()
            .unwrap()
    };
    assert!(brightest(15) > 450 && brightest(0) < 300, "{} {}", brightest(15), brightest(0));
    // forward is up: token 0's blob (row 10 = rear) is in the lower part of its tile
    let (ox, oy) = viz::tile_origin(0);
    let row = |y: u32| (0..viz::ATT_TILE_W).map(|x| a.get_pixel(ox + x, oy + y)[1] as u32).sum::<u32>();
    assert!(row(viz::ATT_TILE_H * 9 / 10) > row(viz::ATT_TILE_H / 10));
    assert!(viz::attention_grid(&att[..100]).is_err());
}

/// The demo rig's cameras with flat images (CAM_BACK at twice the size, its lidar2img scaled
/// alike, so that the cell scaling is exercised).
fn rig_cameras() -> Vec<CameraView> {
    let demo = demo_scene();
    demo.frames[0]
        .cameras
        .iter()
        .map(|c| {
            let l2i = c.lidar2img_original().unwrap();
            let s = if c.name == "CAM_BACK" { 2.0 } else { 1.0 };
            let (w, h) = ((800.0 * s) as u32, (450.0 * s) as u32);
            CameraView {
                name: c.name.clone(),
                image: RgbImage::from_pixel(w, h, Rgb([100, 110, 120])),
                lidar2img: viz::camera::scale_lidar2img(&l2i, s, s),
            }
        })
        .collect()
}

#[test]
fn frame_figure_draws_the_plan_where_the_geometry_puts_it_in_every_camera() {
    let traj = modes();
    let cams = rig_cameras();
    let caption = Caption {
        token: "tok-7".into(),
        scene_token: Some("scene-1".into()),
        index: 1,
        count: 3,
        timestamp_us: Some(1533151604047590),
        since_start_s: Some(0.5),
        timings: vec![("load".into(), 120.0), ("model".into(), 11200.0)],
    };
    let sel = rgb(viz::SELECTED);
    let mut seen_by = std::collections::BTreeSet::new();
    for selected in 0..3 {
        let plan = PlanView { trajectories: &traj, selected, command: viz::MODE_NAMES[selected], gt: Some(gt_plan()) };
        let fig = viz::frame_figure(&cams, &plan, &caption).unwrap();
        keep(&format!("frame_{selected}.png"), &fig);
        assert_eq!(fig.dimensions(), (viz::FRAME_W, viz::FRAME_H));
        let mine = &traj[selected * 12..selected * 12 + 12];
        for c in &cams {
            let (ox, oy) = frame::cell_origin(&c.name).unwrap();
            let l2i = frame::cell_lidar2img(&c.lidar2img, c.image.width(), c.image.height());
            let (cw, ch) = (frame::CELL_W as f64, frame::CELL_H as f64);
            let mut hits = 0;
            for w in mine.chunks_exact(2) {
                let Some((u, v, d)) = scene::project(&l2i, [w[0] as f64, w[1] as f64, viz::GROUND_Z]) else { continue };
                // inside the cell, clear of the camera-name box and the cell border
                let inside = d >= viz::camera::NEAR_M && u >= 2.0 && v >= 26.0 && u < cw - 2.0 && v < ch - 2.0;
                if inside {
                    let p = fig.get_pixel(ox + u.round() as u32, oy + v.round() as u32).0;
                    assert_eq!(p, sel, "mode {selected}, {}: waypoint {w:?} at ({u:.1}, {v:.1})", c.name);
                    hits += 1;
                }
            }
            if hits > 0 {
                seen_by.insert(c.name.clone());
            }
            // where no segment of the plan reaches the cell, nothing is drawn in it
            let (segs, pts) = viz::projected_plan(&l2i, mine, viz::GROUND_Z);
            let reaches =
                segs.iter().any(|&(a, b)| viz::camera::clip_segment(a, b, -8.0, -8.0, cw + 8.0, ch + 8.0).is_some())
                    || pts.iter().any(|p| p.0 > -8.0 && p.1 > -8.0 && p.0 < cw + 8.0 && p.1 < ch + 8.0);
            let drawn = (0..frame::CELL_H)
                .flat_map(|y| (0..frame::CELL_W).map(move |x| (x, y)))
                .filter(|&(x, y)| fig.get_pixel(ox + x, oy + y).0 == sel)
                .count();
            if !reaches {
                assert_eq!(drawn, 0, "mode {selected}: {} does not see the plan", c.name);
            } else if hits > 0 {
                assert!(drawn > 20, "mode {selected}: {} sees it", c.name);
            }
        }
        // the caption's two lines and the BEV panel's title and axes carry text
        assert!(dark(&fig, 0, 2 * frame::CELL_H, 3 * frame::CELL_W, viz::FRAME_H) > 400, "caption");
        assert!(dark(&fig, 3 * frame::CELL_W, 0, viz::FRAME_W, 30) > 100, "BEV title");
        // every camera named (white text on a dark box)
        for name in frame::FRAME_ORDER {
            let (ox, oy) = frame::cell_origin(name).unwrap();
            let white = (oy + 2..oy + 20)
                .flat_map(|y| (ox + 2..ox + 120).map(move |x| (x, y)))
                .filter(|&(x, y)| fig.get_pixel(x, y).0.iter().all(|&c| c > 200))
                .count();
            assert!(white > 30, "{name} labelled");
        }
    }
    for name in ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT"] {
        assert!(seen_by.contains(name), "{name} saw a waypoint: {seen_by:?}");
    }
    let lines =
        frame::caption_lines(&caption, &PlanView { trajectories: &traj, selected: 2, command: "straight", gt: None });
    assert!(lines[0].contains("tok-7") && lines[0].contains("straight") && lines[0].contains("1533151604047590"));
    assert!(lines[1].contains("load 120 ms") && lines[1].contains("model 11.20 s"), "{lines:?}");
    // a camera missing from the list: a grey cell, not an error
    let fig = viz::frame_figure(
        &cams[1..],
        &PlanView { trajectories: &traj, selected: 2, command: "straight", gt: None },
        &caption,
    );
    assert_eq!(fig.unwrap().dimensions(), (viz::FRAME_W, viz::FRAME_H));
}

#[test]
fn gif_has_one_frame_per_figure() {
    use image::AnimationDecoder;
    let tmp = tempfile::tempdir().unwrap();
    let paths: Vec<PathBuf> = (0..3u8)
        .map(|k| {
            let img =
                RgbImage::from_fn(viz::FRAME_W, viz::FRAME_H, |x, y| Rgb([(x % 256) as u8, (y % 256) as u8, 80 * k]));
            let p = tmp.path().join(format!("f{k}.frame.png"));
            img.save(&p).unwrap();
            p
        })
        .collect();
    let gif = tmp.path().join("scene.gif");
    viz::write_gif(&paths, &gif).unwrap();
    let dec = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(std::fs::File::open(&gif).unwrap())).unwrap();
    let frames = dec.into_frames().collect_frames().unwrap();
    assert_eq!(frames.len(), 3);
    let (w, h) = frames[0].buffer().dimensions();
    assert_eq!(w, viz::gif::GIF_WIDTH);
    assert_eq!(h, (viz::FRAME_H as f64 * w as f64 / viz::FRAME_W as f64).round() as u32);
    let small = std::fs::metadata(&gif).unwrap().len();
    assert!(small < 3 * 1024 * 1024, "GIF of 3 frames is {small} bytes");
    assert!(viz::encode_gif(&[], 100, 500).is_err());
    let mixed = [RgbImage::new(10, 10), RgbImage::new(12, 10)];
    assert!(viz::encode_gif(&mixed, 10, 500).is_err());
}

#[test]
fn write_frame_pngs_draws_a_demo_frame_with_and_without_gt() {
    let tmp = tempfile::tempdir().unwrap();
    let mut scene = demo_scene();
    let traj = modes();
    let att = attention();
    let o = viz::FrameOutputs {
        token_attention: &att,
        trajectories: &traj,
        selected: 2,
        stage_ns: &[],
        load_ms: 100.0,
        run_ms: 12000.0,
    };
    scene.frames[1].gt = None;
    for i in [0, 1] {
        let p = viz::write_frame_pngs(tmp.path(), &format!("f{i}"), &scene, i, &o).unwrap();
        let dims = |p: &Path| image::open(p).unwrap().to_rgb8().dimensions();
        assert_eq!(dims(&p.attention), (viz::ATT_W, viz::ATT_H));
        assert_eq!(dims(&p.bev), (viz::PLOT_W, viz::PLOT_H));
        assert_eq!(dims(p.front.as_ref().unwrap()), (800, 450));
        assert_eq!(dims(&p.frame), (viz::FRAME_W, viz::FRAME_H));
        let bev = image::open(&p.bev).unwrap().to_rgb8();
        let gt_px = count_color(&bev, rgb(viz::GT_COLOR));
        assert_eq!(gt_px > 0, i == 0, "frame {i}: ground truth drawn only where the scene has it");
    }
}

/// The demo scene's `gt` (tools/make_demo_scene.py): its first step is the ego's displacement to
/// the next keyframe (can_bus positions, in the frame's LiDAR axes: x right, y forward).
#[test]
fn demo_scene_gt_follows_its_ego_motion() {
    let scene = demo_scene();
    for k in 0..scene.frames.len() - 1 {
        let (a, b) = (&scene.frames[k].can_bus, &scene.frames[k + 1].can_bus);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let yaw = a[16];
        let forward = dx * yaw.cos() + dy * yaw.sin();
        let right = dx * yaw.sin() - dy * yaw.cos();
        let g = GtPlan::from_scene_gt(scene.frames[k].gt.as_ref()).unwrap();
        assert!((g.positions[0][1] - forward).abs() < 0.05, "frame {k}: {:?} vs {forward}", g.positions[0]);
        assert!((g.positions[0][0] - right).abs() < 0.05, "frame {k}: {:?} vs {right}", g.positions[0]);
        // and the frames agree on the path: frame k's step 2 is frame k+1's step 1, shifted
        let h = GtPlan::from_scene_gt(scene.frames[k + 1].gt.as_ref()).unwrap();
        assert!((g.positions[1][1] - g.positions[0][1] - h.positions[0][1]).abs() < 1e-9);
    }
}

#[test]
fn eval_charts_have_their_sizes_and_labels() {
    let tmp = tempfile::tempdir().unwrap();
    let scene_dir = repo().join("assets/demo_scene");
    let scene = demo_scene();
    // predictions: the ground truth 0.4 m to the right
    let preds: serde_json::Map<String, serde_json::Value> = scene
        .frames
        .iter()
        .map(|f| {
            let g = GtPlan::from_scene_gt(f.gt.as_ref()).unwrap();
            (f.token.clone(), json!(g.positions.iter().map(|p| [p[0] + 0.4, p[1]]).collect::<Vec<_>>()))
        })
        .collect();
    let pf = tmp.path().join("pred.json");
    std::fs::write(&pf, json!({ "predictions": preds }).to_string()).unwrap();
    let report = ssr_gpu::eval::evaluate_files(&pf, &[scene_dir]).unwrap();
    assert_eq!(report.n_valid(), 3);
    let out = viz::write_eval_charts(&report, &tmp.path().join("charts")).unwrap();
    assert_eq!(out.len(), 2);
    assert!(out[1].file_name().unwrap().to_str().unwrap().starts_with("l2_per_frame_1_"), "{out:?}");
    let m = image::open(&out[0]).unwrap().to_rgb8();
    keep("metrics.png", &m);
    assert_eq!(m.dimensions(), (viz::charts::METRICS_W, viz::charts::METRICS_H));
    let s = image::open(&out[1]).unwrap().to_rgb8();
    keep("l2_per_frame.png", &s);
    assert_eq!(s.dimensions(), (viz::charts::SCENE_W, viz::charts::SCENE_H));
    let (yl, xl) = (viz::charts::CHART_Y_LABEL_W, viz::charts::CHART_X_LABEL_H);
    for (img, what) in [(&m, "metrics"), (&s, "per frame")] {
        let (w, h) = img.dimensions();
        assert!(dark(img, 0, 0, w, 30) > 150, "{what}: title");
        assert!(dark(img, 0, 40, yl - 6, h - xl) > 100, "{what}: y-axis labels");
        let bottom = h - viz::charts::CHART_MARGIN - xl;
        assert!(dark(img, yl, bottom + 7, w, h) > 100, "{what}: x-axis labels");
    }
}
