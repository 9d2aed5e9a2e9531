"""Simulated robots: scripted ALOHA demonstrations in MuJoCo (gym-aloha)."""
