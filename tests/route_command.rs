//! The navigation command from a route (src/io/route.rs) on routes whose answer is known
//! analytically: straight roads, circular turns of known radius at known speed, a route that
//! starts behind the ego, an ego beside its route; and the clear errors (too short, too few
//! points, NaN, bad route files). CPU only.

use ssr_gpu::io::route::{command_from_route, parse_route, read_route, HORIZON_S};
use ssr_gpu::io::scene::Command;

/// Absolute can_bus of an ego at (x, y) with yaw (rad) and forward speed (m/s).
fn can_bus(x: f64, y: f64, yaw: f64, speed: f64) -> [f64; 18] {
    let mut c = [0.0; 18];
    c[0] = x;
    c[1] = y;
    c[13] = speed;
    c[16] = yaw;
    c[17] = yaw.to_degrees();
    c
}

/// Global frame point of ego-frame (forward, left) for an ego at (x, y, yaw).
fn to_global(x: f64, y: f64, yaw: f64, forward: f64, left: f64) -> [f64; 2] {
    let (s, c) = yaw.sin_cos();
    [x + c * forward - s * left, y + s * forward + c * left]
}

/// A circular turn of radius `r` starting at the ego, tangent to its heading: left when
/// `sign` = 1, right when -1; densely sampled (sagitta of each chord < 1e-5 m).
fn turn(x: f64, y: f64, yaw: f64, r: f64, sign: f64, arc: f64) -> Vec<[f64; 2]> {
    let n = (arc / r / 1e-3).ceil() as usize;
    (0..=n)
        .map(|k| {
            let th = arc / r * k as f64 / n as f64;
            to_global(x, y, yaw, r * th.sin(), sign * r * (1.0 - th.cos()))
        })
        .collect()
}

#[test]
fn straight_road_is_straight_whatever_the_heading() {
    for yaw in [0.0, 1.0, -2.5, 3.1] {
        let (x, y) = (1234.5, -987.25);
        let route = vec![to_global(x, y, yaw, 0.0, 0.0), to_global(x, y, yaw, 100.0, 0.0)];
        let r = command_from_route(&route, &can_bus(x, y, yaw, 10.0)).unwrap();
        assert_eq!(r.command, Command::Straight);
        assert!(r.lateral_m.abs() < 1e-9, "{r:?}");
        assert!((r.forward_m - 30.0).abs() < 1e-9, "{r:?}");
        assert!((r.lookahead_m - 30.0).abs() < 1e-12);
    }
}

/// On a circle of radius R, after an arc L = v·3 s the point is (R sin θ, R (1 − cos θ)) in the
/// ego frame, θ = L / R.
#[test]
fn turns_of_known_radius_at_known_speed() {
    for (r, v, yaw) in [(50.0, 10.0, 0.3), (20.0, 5.0, -1.2), (200.0, 15.0, 2.9), (10.0, 3.0, 0.0)] {
        let (x, y) = (300.0, 40.0);
        let th: f64 = v * HORIZON_S / r;
        let want_left = r * (1.0 - th.cos());
        let want_fwd = r * th.sin();
        for (sign, cmd) in [(1.0, Command::Left), (-1.0, Command::Right)] {
            let route = turn(x, y, yaw, r, sign, v * HORIZON_S + 20.0);
            let got = command_from_route(&route, &can_bus(x, y, yaw, v)).unwrap();
            assert!((got.lateral_m + sign * want_left).abs() < 1e-3, "R {r} v {v}: {got:?}, want left {want_left}");
            assert!((got.forward_m - want_fwd).abs() < 1e-3, "R {r} v {v}: {got:?}");
            let expect = if want_left >= 2.0 { cmd } else { Command::Straight };
            assert_eq!(got.command, expect, "R {r} v {v}: lateral {}", got.lateral_m);
        }
    }
}

/// Radii for which the offset is just under and just over the 2 m threshold at 10 m/s.
#[test]
fn the_two_metre_threshold() {
    // R (1 − cos(30/R)) = d  →  for d near 2, R ≈ 30² / (2 d).
    let solve = |d: f64| {
        let mut r = 900.0 / (2.0 * d);
        for _ in 0..50 {
            let f = r * (1.0 - (30.0 / r).cos()) - d;
            let df = (1.0 - (30.0 / r).cos()) - (30.0 / r) * (30.0 / r).sin();
            r -= f / df;
        }
        r
    };
    for (d, cmd) in [(1.95, Command::Straight), (2.05, Command::Right)] {
        let r = solve(d);
        let route = turn(0.0, 0.0, 0.0, r, -1.0, 60.0);
        let got = command_from_route(&route, &can_bus(0.0, 0.0, 0.0, 10.0)).unwrap();
        assert!((got.lateral_m - d).abs() < 1e-3, "{got:?}");
        assert_eq!(got.command, cmd);
    }
}

/// The look-ahead is measured from the ego's projection, not from the route's first point.
#[test]
fn route_starting_behind_the_ego() {
    let yaw = 0.7;
    // Straight for 40 m behind and 10 m ahead of the ego, then a left turn of R = 30 m.
    let mut route = vec![to_global(0.0, 0.0, yaw, -40.0, 0.0)];
    let (bx, by) = {
        let p = to_global(0.0, 0.0, yaw, 10.0, 0.0);
        (p[0], p[1])
    };
    route.extend(turn(bx, by, yaw, 30.0, 1.0, 60.0));
    let v = 8.0; // 24 m ahead: 10 m straight, then 14 m of arc
    let got = command_from_route(&route, &can_bus(0.0, 0.0, yaw, v)).unwrap();
    let th: f64 = 14.0 / 30.0;
    let want_fwd = 10.0 + 30.0 * th.sin();
    let want_left = 30.0 * (1.0 - th.cos());
    assert!((got.forward_m - want_fwd).abs() < 1e-3 && (got.lateral_m + want_left).abs() < 1e-3, "{got:?}");
    assert_eq!(got.command, Command::Left);
    // Had it started from the route's first point, 24 m would end 16 m behind the ego.
}

/// An ego 3 m left of a straight route (say, in the next lane): the route point is 3 m to its right.
#[test]
fn ego_beside_its_route() {
    let route = vec![[0.0, -3.0], [200.0, -3.0]];
    let got = command_from_route(&route, &can_bus(50.0, 0.0, 0.0, 10.0)).unwrap();
    assert!((got.lateral_m - 3.0).abs() < 1e-9 && (got.forward_m - 30.0).abs() < 1e-9, "{got:?}");
    assert_eq!(got.command, Command::Right);
    // Standing still: the projection itself.
    let got = command_from_route(&route, &can_bus(50.0, 0.0, 0.0, 0.0)).unwrap();
    assert!(got.forward_m.abs() < 1e-9 && (got.lateral_m - 3.0).abs() < 1e-9, "{got:?}");
}

#[test]
fn a_route_ending_exactly_at_the_lookahead_point_is_enough() {
    let route = vec![[0.0, 0.0], [10.0, 0.0], [30.0, 0.0]];
    let got = command_from_route(&route, &can_bus(0.0, 0.0, 0.0, 10.0)).unwrap();
    assert!((got.forward_m - 30.0).abs() < 1e-9, "{got:?}");
}

#[test]
fn clear_errors() {
    let cb = can_bus(0.0, 0.0, 0.0, 10.0);
    let msg = |r: &[[f64; 2]], c: &[f64; 18]| command_from_route(r, c).unwrap_err().to_string();
    let m = msg(&[[0.0, 0.0], [20.0, 0.0]], &cb);
    assert!(
        m.contains("too short") && m.contains("20.00 m") && m.contains("30.00 m ahead") && m.contains("extend"),
        "{m}"
    );
    // Starting behind the ego: only what lies ahead of the projection counts.
    let m = msg(&[[-50.0, 0.0], [25.0, 0.0]], &cb);
    assert!(m.contains("ends 25.00 m beyond"), "{m}");
    let m = msg(&[[0.0, 0.0]], &cb);
    assert!(m.contains("1 point(s); at least 2"), "{m}");
    assert!(msg(&[], &cb).contains("0 point(s)"));
    let m = msg(&[[0.0, 0.0], [f64::NAN, 1.0]], &cb);
    assert!(m.contains("route point 1") && m.contains("finite"), "{m}");
    let m = msg(&[[5.0, 5.0], [5.0, 5.0]], &can_bus(0.0, 0.0, 0.0, 0.0));
    assert!(m.contains("zero length"), "{m}");
    let mut bad = cb;
    bad[16] = f64::INFINITY;
    assert!(msg(&[[0.0, 0.0], [100.0, 0.0]], &bad).contains("can_bus[16] is inf"));
    for e in [
        command_from_route(&[[0.0, 0.0]], &cb).unwrap_err(),
        command_from_route(&[[0.0, 0.0], [1.0, 0.0]], &cb).unwrap_err(),
    ] {
        assert!(matches!(e, ssr_gpu::Error::InvalidInput(_)), "{e:?}");
    }
}

#[test]
fn route_files() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("route.json");
    std::fs::write(&p, r#"{"route_xy": [[0, 0], [10.5, -2]]}"#).unwrap();
    assert_eq!(read_route(&p).unwrap(), vec![[0.0, 0.0], [10.5, -2.0]]);
    let err = |t: &str| parse_route("r.json", t).unwrap_err().to_string();
    assert!(err("{").contains("r.json: not valid JSON"));
    assert!(err("{}").contains("no \"route_xy\" key"));
    assert!(err(r#"{"route_xy": 3}"#).contains("not a list"));
    let m = err(r#"{"route_xy": [[0, 0], [1, "a"]]}"#);
    assert!(m.contains("route_xy[1] is [1,\"a\"], expected [x, y]"), "{m}");
    assert!(err(r#"{"route_xy": [[0, 0, 0], [1, 1]]}"#).contains("route_xy[0]"));
    assert!(err(r#"{"route_xy": [[0, 0]]}"#).contains("1 point(s)"));
    let m = read_route(&dir.path().join("missing.json")).unwrap_err().to_string();
    assert!(m.contains("reading route file") && m.contains("missing.json"), "{m}");
}
