"""Inspect's dispatch: every inspection kind the recipes can call for has its routine."""

from typing import get_args

import pytest
from helpers import MINI, sim_cell

from recipes.schema import Task
from states import inspect_


def _task_models() -> list[type]:
    union, _discriminator = get_args(Task)
    return [get_args(tagged)[0] for tagged in get_args(union)]


def test_the_dispatch_table_covers_every_inspection_kind_of_the_schema():
    kinds = set()
    for model in _task_models():
        (kind,) = get_args(model.model_fields["kind"].annotation)
        if kind == "inspect":
            (what,) = get_args(model.model_fields["inspect"].annotation)
            kinds.add(what)
        else:
            kinds.add(inspect_.AFTER_TASK[kind])  # the inspection after the task's work
    assert kinds == set(inspect_.INSPECTIONS) == {"placement", "print", "fibre", "tape"}
    assert all(callable(routine) for routine in inspect_.INSPECTIONS.values())


@pytest.mark.parametrize(
    ("recipe", "kind"),
    [
        (MINI, "placement"),
        ("tests/data/mini_print.yaml", "print"),
        ("tests/data/mini_preform.yaml", "fibre"),
        ("recipes/afp_tape_inspection.yaml", "tape"),
    ],
)
def test_the_inspection_is_the_one_the_current_task_calls_for(tmp_path, recipe, kind):
    ctx, _, _ = sim_cell(tmp_path, recipe=recipe)
    assert inspect_.inspection_kind(ctx) == kind
