//! Throttle valve simulator (paper Eq. 17). Not built yet: see the open issues.
