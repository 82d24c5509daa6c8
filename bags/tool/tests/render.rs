//! `lkmrl-bag render` on synthesised bags: one GIF frame per recorded step
//! of the chosen episode, a file that decodes as an animated GIF of the
//! asked size and timing, frames that follow the car, and clear errors on a
//! truncated bag, a missing episode and a missing step for --png-step.
//! (The node suite's scene bag is drawn in tests/test_bags_nodes.py.)

mod common;

use common::*;
use lkmrl_bag_tool::render::{render, RenderOptions};
use lkmrl_bag_tool::synth::{synthesize, SynthOptions};
use lkmrl_bags::{BagReader, BagWriter, WriterOptions};
use lkmrl_msgs::Observation;
use std::path::Path;

/// Steps of `episode` in the bag: its observations.
fn steps_of(bag: &Path, episode: u32) -> u32 {
    let r = BagReader::open(bag).unwrap();
    let mut n = 0;
    let mut i = 0;
    r.for_each_message::<lkmrl_bags::BagError, _>(Some(&["/lkmrl/observation".into()]), |m| {
        i += 1;
        let o: Observation = r.decode(m.connection, m.data, i)?;
        n += u32::from(o.episode_id == episode);
        Ok(())
    })
    .unwrap();
    n
}

/// Every frame of a GIF, as RGBA images of the whole canvas.
fn frames(path: &Path) -> (u16, u16, Vec<(u16, Vec<u8>)>) {
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::RGBA);
    let mut d = opts
        .read_info(std::fs::File::open(path).unwrap())
        .expect("a GIF");
    let (w, h) = (d.width(), d.height());
    let mut out = Vec::new();
    while let Some(f) = d.read_next_frame().expect("a decodable frame") {
        // plotters writes whole-canvas frames.
        assert_eq!((f.left, f.top, f.width, f.height), (0, 0, w, h));
        out.push((f.delay, f.buffer.to_vec()));
    }
    (w, h, out)
}

fn small() -> RenderOptions {
    RenderOptions {
        size: (480, 220),
        ..RenderOptions::default()
    }
}

#[test]
fn one_frame_per_step_of_the_chosen_episode() {
    let dir = tmp("render_frames");
    let bag = synth_bag(&dir, "bag", 2, &WriterOptions::default());
    let out = dir.join("ep1.gif");
    let png = dir.join("ep1_step3.png");
    let mut calls = 0u64;
    let report = render(
        &bag,
        &out,
        &RenderOptions {
            episode: Some(1),
            frame_ms: 100,
            png: Some((3, png.clone())),
            ..small()
        },
        |done, total| {
            calls += 1;
            assert_eq!(done, calls);
            assert!(done <= total);
        },
    )
    .unwrap();
    let steps = steps_of(&bag, 1);
    assert!(steps > 10, "{steps}");
    assert_ne!(
        steps,
        steps_of(&bag, 0),
        "episodes of equal length prove little"
    );
    assert_eq!(report.episode, 1);
    assert_eq!(report.frames, steps);
    assert_eq!(report.episodes, vec![0, 1]);
    assert!(!report.from_scene);
    assert_eq!(calls, u64::from(steps));

    let (w, h, f) = frames(&out);
    assert_eq!((w, h), (480, 220));
    assert_eq!(f.len() as u32, steps);
    // 100 ms = 10 centiseconds a frame.
    assert!(f.iter().all(|(delay, _)| *delay == 10));
    // The car moves every step of the episode until its end: consecutive
    // frames differ (the header's step number alone would differ too; the
    // drawing is checked by eye, docs/visualization.md).
    assert!(f.windows(2).all(|p| p[0].1 != p[1].1));
    // The PNG of step 3 exists and decodes to the frame's size.
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 480);
    assert_eq!(u32::from_be_bytes(bytes[20..24].try_into().unwrap()), 220);
}

#[test]
fn default_episode_is_the_lowest() {
    let dir = tmp("render_default");
    let bag = synth_bag(&dir, "bag", 2, &WriterOptions::default());
    let out = dir.join("ep.gif");
    let report = render(&bag, &out, &small(), |_, _| {}).unwrap();
    assert_eq!(report.episode, 0);
    assert_eq!(report.frames, steps_of(&bag, 0));
    assert_eq!(frames(&out).2.len() as u32, report.frames);
}

#[test]
fn bad_inputs_are_named() {
    let dir = tmp("render_errors");
    let bag = synth_bag(&dir, "bag", 1, &WriterOptions::default());
    let out = dir.join("x.gif");
    let e = render(
        &bag,
        &out,
        &RenderOptions {
            episode: Some(7),
            ..small()
        },
        |_, _| {},
    )
    .unwrap_err();
    assert!(
        format!("{e:#}").ends_with("no episode 7 in run 0 (episodes: 0)"),
        "{e:#}"
    );
    let e = render(
        &bag,
        &out,
        &RenderOptions {
            png: Some((100_000, dir.join("p.png"))),
            ..small()
        },
        |_, _| {},
    )
    .unwrap_err();
    assert!(
        format!("{e:#}").starts_with("--png-step 100000: episode 0 has no such step (steps 0..="),
        "{e:#}"
    );

    // A recording cut short (a recorder killed mid-write).
    let mcap = std::fs::read_dir(&bag)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .unwrap();
    let data = std::fs::read(&mcap).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &data[..data.len() * 2 / 3]).unwrap();
    let e = format!("{:#}", render(&cut, &out, &small(), |_, _| {}).unwrap_err());
    assert!(e.starts_with("cannot read the bag "), "{e}");
    assert!(
        e.contains("truncated") && e.contains("lkmrl-bag recover"),
        "{e}"
    );
}

/// Two simulator runs recorded into one bag (episode ids start at 0 again,
/// as in run_demo.sh's two blocks): `run` picks one, and each run's
/// episode has its own frames.
#[test]
fn runs_of_one_bag_are_told_apart() {
    let dir = tmp("render_runs");
    let synth = |name: &str, seed: u64, episodes: u32, start_ns: u64| {
        let bag = dir.join(name);
        synthesize(
            &bag,
            &SynthOptions {
                episodes,
                seed,
                start_ns,
                ..Default::default()
            },
            &WriterOptions::default(),
            |_| {},
        )
        .unwrap();
        bag
    };
    let t0 = 1_700_000_000_000_000_000;
    let first = synth("first", 1, 2, t0);
    let second = synth("second", 9, 1, t0 + 3_600_000_000_000);
    let both = dir.join("both");
    let mut w = BagWriter::create(&both, &WriterOptions::default()).unwrap();
    for src in [&first, &second] {
        let r = BagReader::open(src).unwrap();
        let ids: Vec<_> = r
            .connections()
            .iter()
            .map(|c| {
                let s = c.schema.as_ref().unwrap();
                w.add_topic(&c.topic, &c.type_name, &s.text, &c.offered_qos_profiles)
                    .unwrap()
            })
            .collect();
        for m in r.read_all_sorted(None).unwrap() {
            w.write_raw(ids[m.connection], m.log_time, m.publish_time, &m.data)
                .unwrap();
        }
    }
    w.finish().unwrap();
    let out = dir.join("r.gif");
    let r0 = render(&both, &out, &small(), |_, _| {}).unwrap();
    assert_eq!(
        (r0.runs, r0.episodes.clone(), r0.frames),
        (2, vec![0, 1], steps_of(&first, 0))
    );
    let r1 = render(&both, &out, &RenderOptions { run: 1, ..small() }, |_, _| {}).unwrap();
    assert_eq!(
        (r1.episodes.clone(), r1.frames),
        (vec![0], steps_of(&second, 0))
    );
    assert_ne!(r0.frames, r1.frames, "runs of equal length prove little");
    assert_eq!(frames(&out).2.len() as u32, r1.frames);
    let e = render(&both, &out, &RenderOptions { run: 2, ..small() }, |_, _| {}).unwrap_err();
    assert!(
        format!("{e:#}").ends_with("no run 2 (the bag holds 2 runs of the simulator)"),
        "{e:#}"
    );
}
