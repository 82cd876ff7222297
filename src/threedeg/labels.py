"""The topology classes a place or a scan is labelled with, in the classifier's output order: the values of
labels.csv and map_labels.csv, the classes of a model's config.json and of ``locate --json``'s "classes"."""

CLASSES = ("straight", "junction", "turn")
