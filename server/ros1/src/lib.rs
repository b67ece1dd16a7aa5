pub mod msgs {
    #![allow(clippy::all, non_snake_case, non_camel_case_types, dead_code, unused_imports)]
    include!(concat!(env!("OUT_DIR"), "/ros1_messages.rs"));
}
