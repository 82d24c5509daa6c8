//! The `lifecycle_msgs` services (Kilted, lifecycle_msgs 2.3.0) the managed
//! nodes serve. Written by hand: `build.rs` reads `.msg` files only, and
//! these four are small. The CDR layout is the ROS IDL's: fields in `.srv`
//! order, and a request without fields has the single `uint8` member rosidl
//! gives an empty structure (`structure_needs_at_least_one_member`).

use crate::{State, Transition, TransitionDescription};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// A ROS 2 service type. Its DDS types are
/// `<PACKAGE>::srv::dds_::<NAME>_Request_` and `..._Response_`.
pub trait RosService {
    /// ROS package, e.g. `lifecycle_msgs`.
    const PACKAGE: &'static str;
    /// Service name, e.g. `ChangeState`.
    const NAME: &'static str;
    type Request: Serialize + DeserializeOwned + Clone + std::fmt::Debug + 'static;
    type Response: Serialize + DeserializeOwned + Clone + std::fmt::Debug + 'static;
}

/// The request of a service whose request has no fields.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EmptyRequest {
    pub structure_needs_at_least_one_member: u8,
}

/// `lifecycle_msgs/srv/ChangeState` request: the transition to run (by id;
/// rclcpp also resolves a label when the id is 0).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ChangeStateRequest {
    pub transition: Transition,
}

/// `lifecycle_msgs/srv/ChangeState` response.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChangeStateResponse {
    pub success: bool,
}

/// `lifecycle_msgs/srv/GetState` response.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GetStateResponse {
    pub current_state: State,
}

/// `lifecycle_msgs/srv/GetAvailableStates` response.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GetAvailableStatesResponse {
    pub available_states: Vec<State>,
}

/// `lifecycle_msgs/srv/GetAvailableTransitions` response (also the type of
/// rclcpp's `get_transition_graph` service).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GetAvailableTransitionsResponse {
    pub available_transitions: Vec<TransitionDescription>,
}

macro_rules! service {
    ($marker:ident, $name:literal, $req:ty, $resp:ty) => {
        #[doc = concat!("`lifecycle_msgs/srv/", $name, "`.")]
        #[derive(Debug, Clone, Copy)]
        pub struct $marker;
        impl RosService for $marker {
            const PACKAGE: &'static str = "lifecycle_msgs";
            const NAME: &'static str = $name;
            type Request = $req;
            type Response = $resp;
        }
    };
}

service!(
    ChangeState,
    "ChangeState",
    ChangeStateRequest,
    ChangeStateResponse
);
service!(GetState, "GetState", EmptyRequest, GetStateResponse);
service!(
    GetAvailableStates,
    "GetAvailableStates",
    EmptyRequest,
    GetAvailableStatesResponse
);
service!(
    GetAvailableTransitions,
    "GetAvailableTransitions",
    EmptyRequest,
    GetAvailableTransitionsResponse
);

#[cfg(feature = "ros2-client")]
mod ros2_client_impls {
    use super::*;
    impl ros2_client::Message for EmptyRequest {}
    impl ros2_client::Message for ChangeStateRequest {}
    impl ros2_client::Message for ChangeStateResponse {}
    impl ros2_client::Message for GetStateResponse {}
    impl ros2_client::Message for GetAvailableStatesResponse {}
    impl ros2_client::Message for GetAvailableTransitionsResponse {}
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{from_cdr, to_cdr};

    #[test]
    fn empty_request_is_one_byte_on_the_wire() {
        let bytes = to_cdr(&EmptyRequest::default()).unwrap();
        assert_eq!(bytes, [0, 1, 0, 0, 0]);
        let back: EmptyRequest = from_cdr(&[0, 1, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(back, EmptyRequest::default());
    }

    #[test]
    fn change_state_request_layout() {
        let req = ChangeStateRequest {
            transition: Transition {
                id: Transition::TRANSITION_DEACTIVATE,
                label: "deactivate".into(),
            },
        };
        let bytes = to_cdr(&req).unwrap();
        // id (u8), 3 bytes padding, string length 11 (with NUL), text, NUL.
        let mut want = vec![0, 1, 0, 0, 4, 0, 0, 0, 11, 0, 0, 0];
        want.extend_from_slice(b"deactivate\0");
        assert_eq!(bytes, want);
        assert_eq!(from_cdr::<ChangeStateRequest>(&bytes).unwrap(), req);
    }
}
