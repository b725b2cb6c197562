//! The flight state machine's safety rules on random event sequences (proptest):
//! control is requested only while armed, airborne, enabled and ready; after the pilot takes over,
//! never again until the vehicle disarms.

use homeward::daemon::fsm::{Command, Event, Fsm, FsmConfig, Mode, Phase};
use proptest::prelude::*;

fn event() -> impl Strategy<Value = Event> {
    prop_oneof![
        (
            any::<bool>(),
            any::<bool>(),
            prop_oneof![Just(Mode::Control), (0u32..8).prop_map(Mode::Other)]
        )
            .prop_map(|(armed, airborne, mode)| Event::Vehicle {
                armed,
                airborne,
                mode
            }),
        any::<bool>().prop_map(Event::GpsLost),
        any::<bool>().prop_map(|accepted| Event::ModeAck { accepted }),
        Just(Event::ArrivedHome),
        Just(Event::HomingFailed),
        any::<bool>().prop_map(Event::Ready),
        Just(Event::Tick),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn control_only_when_armed_airborne_enabled_and_not_after_yielding(
        events in prop::collection::vec((event(), 0.0..2.0f64), 1..80), enabled in any::<bool>(),
    ) {
        let mut f = Fsm::new(FsmConfig { enabled, ..FsmConfig::default() });
        let (mut armed, mut airborne, mut ready) = (false, false, false);
        let mut yielded = false;
        let mut t = 0.0;
        for (e, dt) in events {
            t += dt;
            if let Event::Vehicle { armed: a, airborne: b, .. } = e {
                if armed && !a {
                    yielded = false; // a new flight
                }
                armed = a;
                airborne = b;
            }
            if let Event::Ready(r) = e {
                ready = r;
            }
            let cmds = f.step(e, t);
            if cmds.contains(&Command::RequestControl) {
                prop_assert!(enabled && ready && armed && airborne, "control requested while enabled={enabled} ready={ready} armed={armed} airborne={airborne}");
                prop_assert!(!yielded, "control requested again after the pilot took over");
            }
            if f.phase() == Phase::Yielded {
                yielded = true;
            }
        }
    }
}
