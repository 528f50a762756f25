"""Former home of the project, segment and demo commands; kept so that existing imports work.

The commands now live with their stages (binseg.projection.command, binseg.segment, binseg.demo) and the
shared argparse helpers in binseg.cli_args: import from there."""

from binseg.cli_args import (add_input_arguments, add_preprocess_arguments, expand_inputs, load_input_cloud,
                             preprocess_config_from_args)

__all__ = ["add_input_arguments", "add_preprocess_arguments", "expand_inputs", "load_input_cloud",
           "preprocess_config_from_args"]
