"""The LIBERO world's suites and tasks, as data (no simulator import).

The four suites the paper evaluates on, each with LIBERO's ten tasks in LIBERO's own order
(``benchmark.get_benchmark(suite)(task_order_index=0)``) and the task's one language
instruction. Task names are LIBERO's (``task.name``); they are unique across the four suites
and disjoint from the Meta-World task names, so a task name alone says its world and suite.
``tests/envs/test_env_libero.py`` checks this table against the installed ``libero`` package.

Episode lengths are the horizons of the standard LIBERO evaluation (OpenVLA's and openpi's
LIBERO scripts: 220 / 280 / 300 / 520 steps at 20 Hz), each task has LIBERO's 50 fixed
initial states (:data:`LIBERO_INIT_STATES`).
"""

from __future__ import annotations

LIBERO_INIT_STATES = 50
"""Initial states LIBERO ships per task (``suite.get_task_init_states(i)``, float64 [50, state])."""

LIBERO_MAX_STEPS: dict[str, int] = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}

LIBERO_TASKS: dict[str, tuple[tuple[str, str], ...]] = {
    "libero_spatial": (
        ("pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
         "pick up the black bowl between the plate and the ramekin and place it on the plate"),
        ("pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
         "pick up the black bowl next to the ramekin and place it on the plate"),
        ("pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate",
         "pick up the black bowl from table center and place it on the plate"),
        ("pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate",
         "pick up the black bowl on the cookie box and place it on the plate"),
        ("pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate",
         "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate"),
        ("pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate",
         "pick up the black bowl on the ramekin and place it on the plate"),
        ("pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate",
         "pick up the black bowl next to the cookie box and place it on the plate"),
        ("pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate",
         "pick up the black bowl on the stove and place it on the plate"),
        ("pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate",
         "pick up the black bowl next to the plate and place it on the plate"),
        ("pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate",
         "pick up the black bowl on the wooden cabinet and place it on the plate"),
    ),
    "libero_object": (
        ("pick_up_the_alphabet_soup_and_place_it_in_the_basket",
         "pick up the alphabet soup and place it in the basket"),
        ("pick_up_the_cream_cheese_and_place_it_in_the_basket",
         "pick up the cream cheese and place it in the basket"),
        ("pick_up_the_salad_dressing_and_place_it_in_the_basket",
         "pick up the salad dressing and place it in the basket"),
        ("pick_up_the_bbq_sauce_and_place_it_in_the_basket",
         "pick up the bbq sauce and place it in the basket"),
        ("pick_up_the_ketchup_and_place_it_in_the_basket",
         "pick up the ketchup and place it in the basket"),
        ("pick_up_the_tomato_sauce_and_place_it_in_the_basket",
         "pick up the tomato sauce and place it in the basket"),
        ("pick_up_the_butter_and_place_it_in_the_basket",
         "pick up the butter and place it in the basket"),
        ("pick_up_the_milk_and_place_it_in_the_basket",
         "pick up the milk and place it in the basket"),
        ("pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
         "pick up the chocolate pudding and place it in the basket"),
        ("pick_up_the_orange_juice_and_place_it_in_the_basket",
         "pick up the orange juice and place it in the basket"),
    ),
    "libero_goal": (
        ("open_the_middle_drawer_of_the_cabinet",
         "open the middle drawer of the cabinet"),
        ("put_the_bowl_on_the_stove",
         "put the bowl on the stove"),
        ("put_the_wine_bottle_on_top_of_the_cabinet",
         "put the wine bottle on top of the cabinet"),
        ("open_the_top_drawer_and_put_the_bowl_inside",
         "open the top drawer and put the bowl inside"),
        ("put_the_bowl_on_top_of_the_cabinet",
         "put the bowl on top of the cabinet"),
        ("push_the_plate_to_the_front_of_the_stove",
         "push the plate to the front of the stove"),
        ("put_the_cream_cheese_in_the_bowl",
         "put the cream cheese in the bowl"),
        ("turn_on_the_stove",
         "turn on the stove"),
        ("put_the_bowl_on_the_plate",
         "put the bowl on the plate"),
        ("put_the_wine_bottle_on_the_rack",
         "put the wine bottle on the rack"),
    ),
    "libero_10": (
        ("LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
         "put both the alphabet soup and the tomato sauce in the basket"),
        ("LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
         "put both the cream cheese box and the butter in the basket"),
        ("KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
         "turn on the stove and put the moka pot on it"),
        ("KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
         "put the black bowl in the bottom drawer of the cabinet and close it"),
        ("LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
         "put the white mug on the left plate and put the yellow and white mug on the right plate"),
        ("STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
         "pick up the book and place it in the back compartment of the caddy"),
        ("LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
         "put the white mug on the plate and put the chocolate pudding to the right of the plate"),
        ("LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
         "put both the alphabet soup and the cream cheese box in the basket"),
        ("KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
         "put both moka pots on the stove"),
        ("KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
         "put the yellow and white mug in the microwave and close it"),
    ),
}
"""suite -> ((task name, instruction), ...) in LIBERO's task order."""

LIBERO_SUITES: dict[str, list[str]] = {s: [name for name, _ in tasks] for s, tasks in LIBERO_TASKS.items()}
"""suite -> task names, in LIBERO's order (the task's index in its suite is its LIBERO task id)."""

LIBERO_TASK_SUITE: dict[str, str] = {name: s for s, tasks in LIBERO_TASKS.items() for name, _ in tasks}
"""task name -> its suite."""


def libero_task_id(task: str) -> tuple[str, int]:
    """(suite, LIBERO task index) of ``task``; an unknown task is a ValueError."""
    try:
        suite = LIBERO_TASK_SUITE[task]
    except KeyError:
        raise ValueError(f"unknown LIBERO task {task!r}; the suites are {', '.join(LIBERO_SUITES)}") from None
    return suite, LIBERO_SUITES[suite].index(task)


__all__ = ["LIBERO_INIT_STATES", "LIBERO_MAX_STEPS", "LIBERO_TASKS", "LIBERO_SUITES", "LIBERO_TASK_SUITE",
           "libero_task_id"]
