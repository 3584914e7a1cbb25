"""The Lark grammars of nnsynth, installed as the package nnsynth_spec.grammars."""
