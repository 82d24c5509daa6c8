use super::*;

fn header() -> Header {
    Header::new(Time { sec: 1, nanosec: 2 }, "ab")
}

fn sample_command() -> ControlCommand {
    ControlCommand {
        header: header(),
        episode_id: 3,
        step: 4,
        action: ControlCommand::BRAKE,
        throttle: 0.0,
        brake: 1.0,
        action_probabilities: [0.5, 0.25, 0.25],
        cola_updates: 7,
        safety_override: true,
        override_reason: "x".into(),
        override_kind: ControlCommand::OVERRIDE_SHIELD,
        proposed_action: ControlCommand::ACCELERATE,
        belief_fallback: true,
        decision_latency_us: 1.5,
        plan_action: ControlCommand::BRAKE,
        hold_steps: 1,
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn round_trip<T: RosMessage>(msg: &T) {
    let bytes = to_cdr(msg).unwrap();
    assert_eq!(bytes[..4], CDR_LE);
    let back: T = from_cdr(&bytes).unwrap();
    assert_eq!(&back, msg, "{}", T::ROS_TYPE);
}

#[test]
fn round_trip_all_messages() {
    round_trip(&Observation::from_values(
        header(),
        9,
        17,
        &[
            60.0, 10.0, 7.5, 1.25, 1.0, -1.0, 59.6, 10.1, 7.4, 1.3, 0.0, 1.0,
        ],
    ));
    round_trip(&PedestrianBelief {
        header: header(),
        episode_id: 1,
        step: 2,
        hypotheses: vec!["level0_type1".into(), "level1".into()],
        probabilities: vec![0.25, 0.75],
        most_likely: "level1".into(),
        entropy: 0.562,
        updates: 40,
        oracle: false,
        note: String::new(),
    });
    round_trip(&sample_command());
    round_trip(&EpisodeStatus {
        header: header(),
        episode_id: 5,
        step: 600,
        outcome: EpisodeStatus::TIMEOUT,
        car_return: -3.5,
        ped_return: 1.0,
        time_to_destination: 12.5,
        mean_car_speed: 6.0,
        min_distance: 0.8,
        pedestrian_model: "level0_type2".into(),
        missed_deadlines: 2,
        safety_overrides: 9,
        shield_overrides: 8,
        assumption_violations: 1,
        belief_fallback_steps: 3,
    });
    round_trip(&Observation::default());
    round_trip(&PedestrianBelief::default());
    round_trip(&sample_scene());
    round_trip(&Scene::default());
    round_trip(&PedestrianBeliefArray {
        header: header(),
        episode_id: 1,
        step: 2,
        beliefs: vec![
            TrackBelief {
                track_id: 4,
                hypotheses: vec!["level0_type1".into(), "level1".into()],
                probabilities: vec![0.25, 0.75],
                most_likely: "level1".into(),
                entropy: 0.562,
                updates: 40,
                seen: true,
                note: String::new(),
            },
            TrackBelief {
                track_id: 9,
                seen: false,
                note: "not seen".into(),
                ..TrackBelief::default()
            },
        ],
        max_tracks: 16,
        refused_tracks: 1,
        refused_updates_total: 5_000_000_000,
    });
    round_trip(&PedestrianBeliefArray::default());
}

fn sample_scene() -> Scene {
    Scene {
        header: header(),
        episode_id: 7,
        step: 30,
        car_x: 12.5,
        car_speed: 8.0,
        car_action: ControlCommand::BRAKE,
        destination_x: 60.0,
        lane_center_y: -1.75,
        car_length: 4.5,
        car_width: 1.8,
        near_curb_y: -5.0,
        far_curb_y: 5.0,
        pedestrians: vec![ScenePedestrian {
            track_id: 2,
            motion: ScenePedestrian::CROSSING_FROM_FAR,
            line: 33.0,
            radius: 0.3,
            x: 33.0,
            y: 4.0,
            speed: 1.25,
            vx: 0.0,
            vy: -1.25,
            action: -1,
            observed: false,
        }],
        occluders: vec![Occluder {
            x_min: 20.0,
            x_max: 25.0,
            y_min: -4.5,
            y_max: -2.9,
        }],
    }
}

/// Hand-computed CDR of a scene: nested sequences carry their length, each
/// element is aligned as a struct of its own, and int8/bool fields pack.
#[test]
fn scene_cdr_is_byte_exact() {
    let expected = concat!(
        "00010000", // encapsulation CDR_LE                       body
        "01000000", "02000000", // header.stamp 1 s 2 ns          0
        "03000000", "616200", "00", // frame_id "ab" + pad        8
        "07000000", "1e000000", // episode_id 7, step 30          16
        "00004841", // car_x = 12.5                               24
        "00000041", // car_speed = 8.0                            28
        "ff", "000000",   // car_action = BRAKE + pad               32
        "00007042", // destination_x = 60                         36
        "0000e0bf", // lane_center_y = -1.75                      40
        "00009040", // car_length = 4.5                           44
        "6666e63f", // car_width = 1.8                            48
        "0000a0c0", // near_curb_y = -5                           52
        "0000a040", // far_curb_y = 5                             56
        "01000000", // pedestrians: 1 element                     60
        "02000000", // track_id = 2                               64
        "01", "000000",   // motion = CROSSING_FROM_FAR + pad       68
        "00000442", // line = 33                                  72
        "9a99993e", // radius = 0.3                               76
        "00000442", // x = 33                                     80
        "00008040", // y = 4                                      84
        "0000a03f", // speed = 1.25                               88
        "00000000", // vx = 0                                     92
        "0000a0bf", // vy = -1.25                                 96
        "ff", "00", "0000",     // action -1, observed false, pad     100
        "01000000", // occluders: 1 element                       104
        "0000a041", "0000c841", // x_min 20, x_max 25             108
        "000090c0", "9a9939c0", // y_min -4.5, y_max -2.9         116
    );
    assert_eq!(hex(&to_cdr(&sample_scene()).unwrap()), expected);
}

#[test]
fn nan_survives_cdr_bit_exact() {
    let msg = EpisodeStatus {
        time_to_destination: f32::NAN,
        ..Default::default()
    };
    let back: EpisodeStatus = from_cdr(&to_cdr(&msg).unwrap()).unwrap();
    assert_eq!(
        back.time_to_destination.to_bits(),
        msg.time_to_destination.to_bits()
    );
}

/// Hand-computed CDR (little endian, alignment relative to the body start,
/// zero padding) of `sample_command()`.
#[test]
fn control_command_cdr_is_byte_exact() {
    let expected = concat!(
        "00010000", // encapsulation CDR_LE, options 0
        "01000000", // header.stamp.sec = 1                       body 0
        "02000000", // header.stamp.nanosec = 2                   4
        "03000000", // header.frame_id length 3 (incl. NUL)       8
        "616200",   // "ab\0"                                     12
        "00",       // pad to 4                                   15
        "03000000", // episode_id = 3                             16
        "04000000", // step = 4                                   20
        "ff",       // action = -1 (BRAKE)                        24
        "000000",   // pad to 4                                   25
        "00000000", // throttle = 0.0                             28
        "0000803f", // brake = 1.0                                32
        "0000003f", // action_probabilities[0] = 0.5 (no length)  36
        "0000803e", // action_probabilities[1] = 0.25             40
        "0000803e", // action_probabilities[2] = 0.25             44
        "07000000", // cola_updates = 7                           48
        "01",       // safety_override = true                     52
        "000000",   // pad to 4                                   53
        "02000000", // override_reason length 2                   56
        "7800",     // "x\0"                                      60
        "03",       // override_kind = OVERRIDE_SHIELD            62
        "01",       // proposed_action = +1 (ACCELERATE)          63
        "01",       // belief_fallback = true                     64
        "000000",   // pad to 4                                   65
        "0000c03f", // decision_latency_us = 1.5                  68
        "ff",       // plan_action = -1 (BRAKE)                   72
        "01",       // hold_steps = 1                             73
    );
    assert_eq!(hex(&to_cdr(&sample_command()).unwrap()), expected);
}

#[test]
fn sequences_have_length_prefix() {
    let msg = PedestrianBelief {
        hypotheses: vec!["a".into()],
        probabilities: vec![1.0, 0.0],
        ..Default::default()
    };
    let expected = concat!(
        "00010000", "00000000", "00000000", // header, stamp 0
        "01000000", "00", "000000", // frame_id "" + pad
        "00000000", "00000000", // episode_id, step
        "01000000", // hypotheses: 1 element
        "02000000", "6100", "0000", // "a\0" + pad
        "02000000", "0000803f", "00000000", // probabilities [1, 0]
        "01000000", "00", "000000", // most_likely "" + pad
        "00000000", "00000000", // entropy, updates
        "00", "000000", // oracle false + pad
        "01000000", "00", // note ""
    );
    assert_eq!(hex(&to_cdr(&msg).unwrap()), expected);
}

#[test]
fn big_endian_input_decodes() {
    let msg = sample_command();
    let mut bytes = CDR_BE.to_vec();
    bytes.extend(cdr_encoding::to_vec::<_, BigEndian>(&msg).unwrap());
    assert_eq!(from_cdr::<ControlCommand>(&bytes).unwrap(), msg);
}

#[test]
fn trailing_padding_is_ignored() {
    let mut bytes = to_cdr(&sample_command()).unwrap();
    bytes.extend([0, 0, 0]);
    assert_eq!(
        from_cdr::<ControlCommand>(&bytes).unwrap(),
        sample_command()
    );
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    assert!(matches!(
        from_cdr::<ControlCommand>(&[0, 1]),
        Err(CdrError::TooShort(2))
    ));
    assert!(matches!(
        from_cdr::<ControlCommand>(&[0, 7, 0, 0, 1, 2, 3, 4]),
        Err(CdrError::Encapsulation([0, 7]))
    ));
    let bytes = to_cdr(&sample_command()).unwrap();
    for cut in 4..bytes.len() {
        assert!(
            from_cdr::<ControlCommand>(&bytes[..cut]).is_err(),
            "truncated at {cut} decoded"
        );
    }
    // A string length pointing past the end.
    let mut bad = bytes.clone();
    bad[12] = 0xff;
    assert!(from_cdr::<ControlCommand>(&bad).is_err());
}

#[test]
fn type_names() {
    assert_eq!(Observation::ROS_TYPE, "lkmrl_msgs/msg/Observation");
    assert_eq!(Observation::DDS_TYPE, "lkmrl_msgs::msg::dds_::Observation_");
    assert_eq!(
        ControlCommand::DDS_TYPE,
        "lkmrl_msgs::msg::dds_::ControlCommand_"
    );
    assert_eq!(Header::ROS_TYPE, "std_msgs/msg/Header");
    assert_eq!(Time::DDS_TYPE, "builtin_interfaces::msg::dds_::Time_");
    assert_eq!(
        MESSAGE_TYPES,
        [
            "lkmrl_msgs/msg/ControlCommand",
            "lkmrl_msgs/msg/EpisodeStatus",
            "lkmrl_msgs/msg/Observation",
            "lkmrl_msgs/msg/Occluder",
            "lkmrl_msgs/msg/PedestrianBelief",
            "lkmrl_msgs/msg/PedestrianBeliefArray",
            "lkmrl_msgs/msg/Scene",
            "lkmrl_msgs/msg/ScenePedestrian",
            "lkmrl_msgs/msg/TrackBelief",
        ]
    );
}

#[test]
fn constants() {
    assert_eq!(ControlCommand::ACCELERATE, 1i8);
    assert_eq!(ControlCommand::CRUISE, 0i8);
    assert_eq!(ControlCommand::BRAKE, -1i8);
    assert_eq!(EpisodeStatus::RUNNING, 0u8);
    assert_eq!(EpisodeStatus::COLLISION, 1u8);
    assert_eq!(EpisodeStatus::ARRIVED, 2u8);
    assert_eq!(EpisodeStatus::TIMEOUT, 3u8);
    let names: Vec<_> = ControlCommand::CONSTANTS.iter().map(|c| c.name).collect();
    assert_eq!(
        names,
        [
            "ACCELERATE",
            "CRUISE",
            "BRAKE",
            "OVERRIDE_NONE",
            "OVERRIDE_INVALID_OBSERVATION",
            "OVERRIDE_NON_FINITE_POLICY",
            "OVERRIDE_SHIELD",
            "OVERRIDE_ASSUMPTION_VIOLATION",
            "OVERRIDE_NO_SAFE_ACTION",
            "OVERRIDE_OUT_OF_ORDER",
        ]
    );
    assert_eq!(ControlCommand::OVERRIDE_OUT_OF_ORDER, 6u8);
    assert_eq!(ControlCommand::OVERRIDE_NONE, 0u8);
    assert_eq!(ControlCommand::OVERRIDE_SHIELD, 3u8);
    assert_eq!(
        ControlCommand::probability_index(ControlCommand::BRAKE),
        Some(0)
    );
    assert_eq!(
        ControlCommand::probability_index(ControlCommand::CRUISE),
        Some(1)
    );
    assert_eq!(
        ControlCommand::probability_index(ControlCommand::ACCELERATE),
        Some(2)
    );
    assert_eq!(ControlCommand::probability_index(5), None);
}

#[test]
fn schema_text_follows_rosbag2() {
    let sep = "=".repeat(80);
    let expected = format!(
        "{}\n{sep}\nMSG: std_msgs/Header\n{}\n{sep}\nMSG: builtin_interfaces/Time\n{}",
        Observation::DEFINITION,
        Header::DEFINITION,
        Time::DEFINITION
    );
    assert_eq!(Observation::SCHEMA, expected);
    assert_eq!(Observation::SCHEMA_ENCODING, "ros2msg");
    assert_eq!(
        Header::SCHEMA,
        format!(
            "{}\n{sep}\nMSG: builtin_interfaces/Time\n{}",
            Header::DEFINITION,
            Time::DEFINITION
        )
    );
    assert_eq!(Time::SCHEMA, Time::DEFINITION);
    assert!(Observation::DEFINITION.contains("float32 prev_ped_action"));
    // Nested messages of this package follow, each once, in rosbag2's order
    // (sorted names, depth first).
    assert_eq!(
        Scene::SCHEMA,
        format!(
            "{}\n{sep}\nMSG: lkmrl_msgs/Occluder\n{}\n{sep}\nMSG: lkmrl_msgs/ScenePedestrian\n{}\n{sep}\nMSG: std_msgs/Header\n{}\n{sep}\nMSG: builtin_interfaces/Time\n{}",
            Scene::DEFINITION,
            Occluder::DEFINITION,
            ScenePedestrian::DEFINITION,
            Header::DEFINITION,
            Time::DEFINITION
        )
    );
}

#[test]
fn observation_values_follow_field_names() {
    let v: [f32; 12] = std::array::from_fn(|i| i as f32 + 0.5);
    let obs = Observation::from_values(header(), 1, 2, &v);
    assert_eq!(obs.values(), v);
    assert!(obs.is_finite());
    // The 12 values are the Observation fields after header/episode_id/step,
    // in .msg order, and from_values puts value i into the field named i.
    let names: Vec<_> = Observation::FIELDS[3..].iter().map(|f| f.name).collect();
    assert_eq!(names, Observation::VALUE_NAMES);
    let json = serde_json::to_value(&obs).unwrap();
    for (i, name) in Observation::VALUE_NAMES.iter().enumerate() {
        assert_eq!(json[name].as_f64().unwrap() as f32, v[i], "{name}");
    }
    let mut bad = obs.clone();
    bad.prev_car_speed = f32::INFINITY;
    assert!(!bad.is_finite());
}

#[test]
fn time_helpers() {
    let t = Time::from_nanos(-1_500_000_000);
    assert_eq!(
        t,
        Time {
            sec: -2,
            nanosec: 500_000_000
        }
    );
    assert_eq!(t.as_nanos(), -1_500_000_000);
    assert_eq!(Time::from_secs_f64(0.05).nanosec, 50_000_000);
    assert!((Time::from_secs_f64(12.25).as_secs_f64() - 12.25).abs() < 1e-9);
    assert!(Time::now().sec > 1_600_000_000);
}
