"""A pickle that would run code when opened: it creates `mark` (tests assert that it never appears)."""


class Payload:
    def __init__(self, mark):
        self.mark = mark

    def __reduce__(self):
        return (open, (str(self.mark), "w"))
