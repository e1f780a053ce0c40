"""Session-wide test set-up: pymavlink's dialect, each parallel worker's own ports, the test tiers.

pymavlink's mavutil picks its dialect module (MAVLink 1 or 2) from the MAVLINK20 environment
variable when it is first imported, and mavwp asks the same variable at run time; set it before any
test module imports pymavlink so the two always agree, whatever order the tests run in.

Ports: a test that needs a fixed UDP port takes one from `thruster_bus.bus.free_udp_port` (or
binds port 0). Under pytest-xdist each worker draws from its own slice of free_udp_port's range
(OBFN_FREE_PORTS, inherited by the SIL processes a test starts), so two workers never draw the
same port in the moment between a draw and the bind. Virtual CAN channels are per process
(python-can `virtual`), named after the test.

Tiers (markers declared in pyproject.toml; the Makefile selects on them):
* `sil`: starts SIL or vehicle processes, or flies a lockstep SIL (in process or not);
* `slow`: a long simulation or a test that takes seconds of CPU;
* `realtime`: judged on the wall clock with real processes; needs a quiet CPU, so `make test`
  runs these one at a time after the parallel part, never beside another test.
`make test-fast` is everything else: unit tests on simulated clocks.
The tables below mark by module and by test; a test marked in its own file keeps its mark.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MAVLINK20", "1")


def _worker_port_slice() -> None:
    worker, count = os.environ.get("PYTEST_XDIST_WORKER"), os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if not worker or not count or "OBFN_FREE_PORTS" in os.environ:
        return
    from thruster_bus.bus import _free_port_range

    low, high = _free_port_range()
    index, n = int(worker.removeprefix("gw")), int(count)
    width = (high - low) // n
    os.environ["OBFN_FREE_PORTS"] = f"{low + index * width}-{low + (index + 1) * width}"


_worker_port_slice()

# Module (path under tests/) -> markers for every test in it.
MODULE_MARKS: dict[str, tuple[str, ...]] = {
    "test_sil_e2e.py": ("sil", "slow"),  # two-process lockstep SIL runs and loopback flights
    "test_gcs_sil.py": ("sil", "slow", "realtime"),  # the ground tool acts on a running flight
    "test_gcs_tlog.py": ("sil",),  # a stand-in vehicle streaming on its own thread, in real time
    "test_mavproxy_interop.py": ("sil", "slow"),  # the real obfn-autopilot process and MAVProxy
    "test_mavsdk_interop.py": ("sil", "slow"),  # the real obfn-autopilot process and MAVSDK
    "test_yardstick_sil.py": ("sil", "slow"),
    "test_campaign.py": ("slow",),  # the paper's campaign, six full flights
    "robustness/test_sil_faults.py": ("sil", "slow", "realtime"),  # a real-time two-process SIL
}

# Tests (path::name; a parametrized test's every case) -> markers. `slow`: seconds of CPU each
# (measured: more than about 1 s on this 2-core machine under load).
TEST_MARKS: dict[str, tuple[str, ...]] = {
    "test_plant.py::test_incipient_fault_in_the_plant_follows_eq_33_and_spares_the_others": ("slow",),
    "test_model.py::test_roll_and_pitch_do_not_return_when_cg_above_cb": ("slow",),
    "test_model.py::test_roll_and_pitch_return_to_level_when_cg_below_cb": ("slow",),
    "robustness/test_faults.py::test_a_silent_thruster_is_flagged_then_offline_after_3_s_and_back_when_heard": (
        "slow",
    ),
    "robustness/test_faults.py::test_killing_the_command_sender_stops_every_esc_at_its_first_poll_after_200_ms": (
        "sil",
        "slow",
        "realtime",
    ),
    "robustness/test_faults.py::test_lost_repeated_and_reordered_frames_are_counted_and_never_make_a_wrong_command": (
        "slow",
    ),
    "robustness/test_fuzz_can.py::test_a_long_fuzz_is_counted_per_kind_and_delivers_only_sent_commands": (
        "slow",
    ),
    "robustness/test_fuzz_can.py::test_lost_repeated_and_reordered_frames_never_mix_two_commands": ("slow",),
    "robustness/test_fuzz_can.py::test_random_frames_and_damaged_transfers_never_reach_the_thrusters": (
        "slow",
    ),
    "robustness/test_fuzz_files.py::test_any_text_as_a_parameter_or_mission_file": ("slow",),
    "robustness/test_fuzz_files.py::test_fuzzed_mission_files_load_valid_or_are_refused": ("slow",),
    "robustness/test_fuzz_mavlink.py::test_fuzzed_datagrams_change_only_what_valid_messages_may": ("slow",),
    "robustness/test_fuzz_mavlink.py::test_heartbeat_keeps_its_rate_while_fuzzed": ("slow",),
    "robustness/test_fuzz_mavlink.py::test_signed_fuzz_reaches_the_handlers_and_refuses_every_kind_of_forgery": (
        "slow",
    ),
    "robustness/test_fuzz_mavlink.py::test_with_a_key_only_genuine_fresh_frames_reach_a_handler": ("slow",),
    "robustness/test_fuzz_mavlink.py::test_without_the_key_nothing_is_accepted_at_all": ("slow",),
    "robustness/test_fuzz_sensor_link.py::test_a_long_sensor_fuzz_reaches_every_record_kind": ("slow",),
    "robustness/test_fuzz_sensor_link.py::test_decoded_fuzz_into_the_navigation_filter_never_raises": (
        "slow",
    ),
    "robustness/test_fuzz_sensor_link.py::test_fuzz_on_the_sensor_link_while_flying_never_reaches_the_thrusters": (
        "slow",
    ),
    "robustness/test_fuzz_sensor_link.py::test_fuzzed_sensor_frames_decode_to_records_or_are_dropped": (
        "slow",
    ),
    "robustness/test_load.py::test_in_lockstep_the_flight_under_load_is_the_quiet_flight_bit_for_bit": (
        "sil",
        "slow",
    ),
    "robustness/test_nothing_lost.py::test_a_crash_between_write_and_rename_leaves_the_old_file": ("slow",),
    "robustness/test_nothing_lost.py::test_a_kill_during_rewrites_leaves_the_old_or_the_new_file": ("slow",),
    "robustness/test_nothing_lost.py::test_the_autopilot_log_keeps_all_but_the_block_being_filled": ("slow",),
    "robustness/test_nothing_lost.py::test_the_tlog_is_readable_and_loses_at_most_its_buffer": ("slow",),
    "robustness/test_security.py::test_the_autopilot_process_listens_on_loopback_only": ("sil", "slow"),
    "robustness/test_security.py::test_the_plant_process_listens_on_loopback_only": ("sil", "slow"),
    "test_atc_pid.py::test_pid_integrator_takes_the_steady_load_of_a_current": ("slow",),
    "test_bus_esc.py::test_status_and_node_status_rates_and_content": ("slow",),
    "test_bus_health.py::test_a_50_percent_loss_is_flagged_within_the_bound_under_chatter_and_steady": (
        "slow",
    ),
    "test_bus_health.py::test_a_healthy_thruster_under_100_hz_chatter_raises_no_alarm": ("slow",),
    "test_bus_health.py::test_a_partly_failed_thruster_stays_commanded_and_judged_and_clears_when_it_recovers": (
        "slow",
    ),
    "test_bus_health.py::test_a_status_sampled_at_any_phase_of_the_chatter_gives_no_deficit": ("slow",),
    "test_bus_health.py::test_a_thruster_faster_than_its_model_is_judged_by_the_range_of_lags": ("slow",),
    "test_bus_health.py::test_an_instantaneous_comparison_is_fooled_by_the_phase": ("slow",),
    "test_bus_log.py::test_a_killed_recorder_keeps_its_frames": ("sil", "slow"),
    "test_bus_plant.py::test_a_healthy_bank_under_hard_manoeuvres_raises_no_alarm": ("slow",),
    "test_bus_plant.py::test_abrupt_partial_loss_is_flagged_within_the_hold_time": ("slow",),
    "test_bus_plant.py::test_incipient_loss_is_flagged_when_it_crosses_the_line": ("slow",),
    "test_bus_plant.py::test_total_loss_and_intermittent_stay_flagged_and_clearing_restores": ("slow",),
    "test_bus_roundtrip.py::test_across_two_processes_on_udp_multicast": ("sil", "slow"),
    "test_campaign_loop.py::test_results_json_carries_the_interface_fields": ("slow",),
    "test_campaign_loop.py::test_the_controller_sees_the_state_of_delay_ticks_ago": ("slow",),
    "test_campaign_loop.py::test_the_declared_funnel_is_written_from_the_spec_before_the_run": ("slow",),
    "test_current.py::test_mean_variance_and_autocorrelation_match_the_analytic_process": ("slow",),
    "test_estimator.py::test_depth_measured_50_ms_before_it_arrives_gives_no_heave_bias_on_a_constant_descent": (
        "slow",
    ),
    "test_estimator.py::test_fusing_the_late_usbl_fix_at_its_measurement_time_beats_ignoring_the_delay": (
        "slow",
    ),
    "test_estimator.py::test_nees_is_within_its_chi_square_bounds": ("slow",),
    "test_estimator.py::test_usbl_outage_of_30_s_degrades_gracefully": ("slow",),
    "test_feasibility.py::test_a_tiny_sweep_writes_its_json_and_figure_and_never_holds_a_violated_rung": (
        "slow",
    ),
    "test_funnel_events.py::test_the_paper_spiral_joins_its_legs_without_a_rearm": ("slow",),
    # obfn-sil up: two autopilot processes and a plant process, in lockstep (12.6 s of CPU)
    "test_fleet_wire.py::test_two_vehicles_up_in_lockstep_are_one_fleet_on_one_port": ("sil", "slow"),
    "test_gcs_protocol.py::test_signing_setup_on_a_trusted_link": ("slow",),
    "test_mission_guidance.py::test_a_dive_comes_to_rest_at_its_end_depth_never_past_it": ("slow",),
    "test_mission_guidance.py::test_every_joint_is_c2_and_the_derivatives_are_the_derivatives": ("slow",),
    "test_mission_guidance.py::test_the_app_keeps_the_funnel_across_legs_that_join": ("slow",),
    "test_model.py::test_constant_surge_force_reaches_the_table_1_drag_balance": ("slow",),
    "test_model.py::test_kinetic_energy_is_conserved_without_damping_restoring_and_thrust": ("slow",),
    "test_plant.py::test_odd_advance_pattern_gives_the_same_trajectory": ("slow",),
    "test_plant.py::test_same_seed_same_run_and_different_seed_different_run": ("slow",),
    "test_plant.py::test_vehicle_drifts_with_a_steady_current": ("slow",),
    "test_ppatc.py::test_a_sample_forced_outside_gives_finite_force_one_event_and_recovery": ("slow",),
    "test_ppatc.py::test_paper_gain_needs_f_above_r_k2_over_2_and_rule_i_removes_that_need": ("slow",),
    "test_ppatc.py::test_ppatc_holds_rho_inf_with_model_error_and_current": ("slow",),
    "test_ppatc.py::test_ppatc_holds_the_funnel_and_rho_inf_on_the_spiral_at_400_hz": ("slow",),
    # 2-5 s each in `make test-fast --durations` (2026-12-21): seconds of CPU, so `slow`
    "test_ppatc.py::test_rule_viii_lambda_floor_keeps_a_velocity_estimate_bias_from_riding_the_funnel": (
        "slow",
    ),
    "test_funnel_follow.py::test_the_funnel_follows_a_growing_sigma_and_comes_back_no_lower_than_declared": (
        "slow",
    ),
    "test_dataflash.py::test_mavlogdump_lists_every_message_type_of_a_60_s_flight": ("slow",),
    "test_dataflash.py::test_the_merged_log_shows_estimate_truth_and_true_error_in_one_file": ("slow",),
    "test_kernels.py::test_a_whole_trajectory_compiled_equals_the_same_code_run_as_python": ("slow",),
    "test_gcs_protocol.py::test_status_shows_mode_funnel_thrusters_and_loop": ("slow",),
    "robustness/test_fuzz_files.py::test_the_fuzzed_files_are_not_all_refused": ("slow",),
    "test_fleet_kernel.py::test_fault_detection_the_vehicles_monitor_flags_a_fault_within_its_bound_and_a_healthy_node_never": (
        "slow",
    ),
    "test_protocol.py::test_mavlogdump_reads_esc_info_esc_status_and_funnel_by_name": ("slow",),
    "robustness/test_nothing_lost.py::test_the_can_log_keeps_every_frame_its_writer_handled": ("slow",),
    "test_scenarios.py::test_a_scenario_in_real_time_is_judged_on_one_clock": ("sil", "slow", "realtime"),
    "test_scenarios.py::test_an_esc_killed_over_getset_goes_silent_stops_its_thruster_and_is_flagged_offline": (
        "slow",
    ),
    "test_scenarios.py::test_suite_scenario_passes_over_the_full_sil_in_lockstep": ("sil", "slow"),
    "test_sensor_link.py::test_an_outage_withholds_exactly_the_records_measured_in_it": ("slow",),
    "test_sensor_link.py::test_every_default_sensor_arrives_with_its_values_frame_and_time": ("slow",),
    "test_sensors.py::test_the_exact_pose_is_the_frames_own_for_the_whole_paper_spiral": ("slow",),
    "test_sim_gate.py::test_a_lockstep_scenario_run_is_the_same_frame_for_frame_every_time": ("sil", "slow"),
    "test_sim_gate.py::test_behind_the_gate_emulated_command_timing_is_the_same_run_every_time": (
        "sil",
        "slow",
    ),
    "test_timing_emulation.py::test_over_the_sil_another_timing_seed_is_another_run_and_zero_timing_is_todays_run": (
        "sil",
        "slow",
    ),
}

# The longest tests that run on their own (no shared fixture), longest first: `make test` hands them
# out before the rest, so the two xdist workers finish together instead of one idling while the other
# flies a long test handed out last. (Groups of tests sharing a module fixture go first anyway:
# xdist's loadgroup schedules the groups with the most tests first.) From the --durations of a CI run
# on two cores (seconds); a test left out or renamed only loses its place, never its run.
LONGEST_FIRST: tuple[str, ...] = (
    "test_fleet_kernel.py::test_b1_equals_campaign_fly_whole_abrupt_flight",  # 191
    "test_scenarios.py::test_suite_scenario_passes_over_the_full_sil_in_lockstep",  # 19-58 per case
    "test_timing_emulation.py::test_over_the_sil_another_timing_seed_is_another_run_and_zero_timing_is_todays_run",  # 50
    "test_fleet_wire.py::test_two_vehicles_up_in_lockstep_are_one_fleet_on_one_port",  # 34
    "test_sim_gate.py::test_behind_the_gate_emulated_command_timing_is_the_same_run_every_time",  # 29
    "test_sim_gate.py::test_a_lockstep_scenario_run_is_the_same_frame_for_frame_every_time",  # 27
    "robustness/test_load.py::test_in_lockstep_the_flight_under_load_is_the_quiet_flight_bit_for_bit",  # 24
    "test_yardstick_sil.py::test_the_true_funnel_check_holds_at_the_declared_funnel_and_fails_it_tightened",  # 23
    "test_fleet_campaign.py::test_one_and_two_workers_and_a_killed_worker_equal_serial",  # 20
    "test_bus_health.py::test_a_healthy_thruster_under_100_hz_chatter_raises_no_alarm",  # 18
)

# Module-scoped fixtures that fly a long simulation: every test using one is `slow`.
EXPENSIVE_FIXTURES = frozenset(
    {"campaign", "monte_carlo", "perturbed_runs", "paper_run", "default_run", "flight", "recording"}
)


def _module_fixtures(item: pytest.Item) -> tuple[str, ...]:
    """The module- or package-scoped fixtures of the tests' own files that this test uses."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return ()
    names = []
    for name, defs in info.name2fixturedefs.items():
        d = defs[-1]
        if d.scope in ("module", "package") and str(d.baseid).startswith("tests/"):
            names.append(name)
    return tuple(sorted(names))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    root = config.rootpath / "tests"
    modules: dict[str, object] = {}
    first = {name: k for k, name in enumerate(LONGEST_FIRST)}
    place: dict[int, int] = {}
    for item in items:
        try:
            module = item.path.relative_to(root).as_posix()
        except ValueError:
            continue
        name = item.originalname if isinstance(item, pytest.Function) else item.name
        if isinstance(item, pytest.Function):
            modules[module] = item.module
        place[id(item)] = first.get(f"{module}::{name}", len(first))
        marks = MODULE_MARKS.get(module, ()) + TEST_MARKS.get(f"{module}::{name}", ())
        if EXPENSIVE_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            marks += ("slow",)
        have = {m.name for m in item.iter_markers()}
        for mark in dict.fromkeys(marks):
            if mark not in have:
                item.add_marker(getattr(pytest.mark, mark))
        # pytest-xdist --dist loadgroup: the tests that share a module-scoped fixture (one SIL
        # flight, one campaign, one recording) go to one worker, which computes it once; every
        # other test is handed out on its own.
        shared = _module_fixtures(item)
        if shared and "xdist_group" not in have:
            item.add_marker(pytest.mark.xdist_group(f"{module}:{'+'.join(shared)}"))
    items.sort(key=lambda item: place.get(id(item), len(first)))  # stable: otherwise as collected
    stale = [
        k
        for k in TEST_MARKS
        if k.split("::")[0] in modules and not hasattr(modules[k.split("::")[0]], k.split("::")[1])
    ]
    stale += [k for k in MODULE_MARKS if not (root / k).exists()]
    if stale:  # a test renamed or moved: its tier would be lost without a word
        raise pytest.UsageError(f"tests/conftest.py marks tests that do not exist: {stale}")
